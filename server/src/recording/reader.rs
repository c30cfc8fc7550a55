//! Reading a recording back, whole or as far as its complete chunks go.
use super::RecordingError;
use mcap::records::Metadata;
use serde::Serialize;
use std::collections::BTreeMap;

/// What a recording holds, read back.
#[derive(Debug, Clone, Serialize)]
pub struct Contents {
    /// Messages per topic.
    pub channels: BTreeMap<String, u64>,
    pub messages: u64,
    /// From the first to the last message's log time, s.
    pub duration_s: f64,
    /// Whether the whole file read (a `.partial` of a killed process ends early).
    pub complete: bool,
}

/// Reads a recording message by message (chunk CRCs checked). A file that ends early (a killed
/// process) gives what its complete chunks hold, with `complete: false`; `sink` sees each message.
/// Anything but an MCAP file is an error.
pub fn read(
    bytes: &[u8],
    mut sink: impl FnMut(&mcap::Message<'static>) -> Result<(), RecordingError>,
) -> Result<Contents, RecordingError> {
    use mcap::read::Options;
    if !bytes.starts_with(mcap::MAGIC) {
        return Err(RecordingError::NotMcap);
    }
    let stream = mcap::MessageStream::new_with_options(
        bytes,
        Options::IgnoreEndMagic | Options::ValidateChunkCrcs,
    )?;
    let mut channels = BTreeMap::new();
    let (mut first, mut last, mut messages) = (u64::MAX, 0u64, 0u64);
    let mut complete = true;
    for m in stream {
        let m = match m {
            Ok(m) => m,
            Err(e) => {
                tracing::debug!(error = %e, messages, "the recording ends early");
                complete = false;
                break;
            }
        };
        sink(&m)?;
        *channels.entry(m.channel.topic.clone()).or_insert(0) += 1;
        first = first.min(m.log_time);
        last = last.max(m.log_time);
        messages += 1;
    }
    if complete && mcap::read::footer(bytes).is_err() {
        complete = false;
    }
    Ok(Contents {
        channels,
        messages,
        duration_s: if messages > 0 {
            (last - first) as f64 * 1e-9
        } else {
            0.0
        },
        complete,
    })
}

/// Re-encodes the readable messages of `bytes` into a new, whole MCAP file written to `out` (for a
/// `.partial` left by a killed process).
pub fn recover<W: std::io::Write + std::io::Seek>(
    bytes: &[u8],
    out: W,
) -> Result<Contents, RecordingError> {
    let mut w = mcap::WriteOptions::new()
        .library(concat!("spinesweep ", env!("CARGO_PKG_VERSION")))
        .compression_threads(0)
        .create(out)?;
    let contents = read(bytes, |m| Ok(w.write(m)?))?;
    w.write_metadata(&Metadata {
        name: "spinesweep.recovered".into(),
        metadata: BTreeMap::from([(
            "note".to_string(),
            "re-encoded from the complete chunks of a recording that was never finished"
                .to_string(),
        )]),
    })?;
    w.finish()?;
    let mut out = w.into_inner();
    out.flush()?;
    Ok(contents)
}
