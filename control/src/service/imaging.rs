//! The simulated ultrasound machine, on its own thread (`spinesweep-us`).
//!
//! Rendering a 640×480 B-mode frame and running the detector on it take milliseconds — longer than
//! a control period — so the real-time loop does neither. At each frame time it hands the probe's
//! true pose and contact force to this thread (a bounded channel, `try_send`), and picks the result
//! up in a later cycle (`try_recv`): the detection for the guidance, the frame's pixels in a pool
//! buffer for the server. A real ultrasound machine delivers its frames the same way, some tens of
//! milliseconds after acquisition; the guidance uses the frame's own time and pose, so the delay
//! is accounted for.
//!
//! The machine's delay is [`UltrasoundConfig::latency_s`](crate::ultrasound::UltrasoundConfig):
//! in real time a result that comes later than that is used when it comes; at
//! [`Speed::Max`](crate::rt::Speed::Max) (a simulated clock) the loop waits for a frame once its
//! delay has passed, so that a batch run is deterministic and sees what a real-time run would.

use crate::detector::{Detection, SpinousDetector};
use crate::ultrasound::{Frame, UltrasoundRenderer};
use nalgebra::Isometry3;
use std::sync::mpsc::{sync_channel, Receiver, SyncSender};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Duration;

/// What the guidance is told of a frame: the detected process's lateral offset in the image, m,
/// and how confident the detector is of it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Steer {
    pub offset_m: f64,
    pub confidence: f64,
}

/// Stands between the detector and the guidance on the ultrasound thread, and may change what the
/// guidance is told of the frame taken at `t_frame` (loop time, s). The frame's own record keeps
/// the detector's output. [`crate::inject`]'s stuck detector is one.
pub trait DetectionFilter: Send + Sync {
    fn filter(&self, t_frame: f64, steer: &mut Steer);
}

/// A scan's renderer and detector. Built on the caller's thread, moved to the imager when the scan
/// starts, and freed there.
pub(super) struct Imaging {
    pub scan_id: i64,
    pub renderer: UltrasoundRenderer,
    pub detector: SpinousDetector,
    pub filter: Option<Arc<dyn DetectionFilter>>,
}

/// One acquisition: where the probe was and how hard it pressed when the frame was taken.
#[derive(Debug, Clone, Copy)]
pub(super) struct Acquire {
    pub scan_id: i64,
    /// Frame number within the scan, from 0.
    pub index: u32,
    pub t: f64,
    pub pose: Isometry3<f64>,
    pub force_n: f64,
    /// Taken during the sweep (kept in the scan's record).
    pub sweep: bool,
}

pub(super) enum ToImager {
    Begin(Box<Imaging>),
    Acquire(Acquire),
    /// The scan is over: free its renderer and detector.
    End,
}

/// What the machine made of one acquisition.
pub(super) struct Imaged {
    pub req: Acquire,
    pub detection: Detection,
    /// The detection's lateral offset and depth, m, and whether it counts.
    pub offset_m: f64,
    pub depth_m: f64,
    pub confident: bool,
    /// What the guidance is told (the detector's offset and confidence, unless a filter changed
    /// them).
    pub steer: Steer,
    /// The true lateral offset of a visible process in the image, m (evaluation only).
    pub true_offset_m: Option<f64>,
    /// The pixels in a pool buffer; `None` when the pool was empty (the frame is not published,
    /// its detection still guides).
    pub frame: Option<Frame>,
}

/// The loop's ends of the imager's channels, and its thread.
pub(super) struct Imager {
    pub to: SyncSender<ToImager>,
    pub from: Receiver<Imaged>,
    pub thread: JoinHandle<()>,
}

/// Requests in flight at most (a frame every 100 ms and a result within tens of ms: one or two).
const QUEUE: usize = 8;

/// Starts the imager. It takes frame buffers from `pool`; with `wait_for_buffers` (a simulated
/// clock) it waits up to 2 s for the server to give one back rather than not publish the frame.
pub(super) fn spawn(pool: Receiver<Frame>, wait_for_buffers: bool) -> std::io::Result<Imager> {
    let (to_tx, to_rx) = sync_channel::<ToImager>(QUEUE);
    let (from_tx, from_rx) = sync_channel::<Imaged>(QUEUE);
    let thread = std::thread::Builder::new()
        .name("spinesweep-us".into())
        .spawn(move || run(&to_rx, &from_tx, &pool, wait_for_buffers))?;
    Ok(Imager {
        to: to_tx,
        from: from_rx,
        thread,
    })
}

fn run(
    requests: &Receiver<ToImager>,
    results: &SyncSender<Imaged>,
    pool: &Receiver<Frame>,
    wait_for_buffers: bool,
) {
    let mut scan: Option<(Box<Imaging>, Frame)> = None;
    // Ends when the loop drops its sender (the service has stopped).
    while let Ok(msg) = requests.recv() {
        match msg {
            ToImager::Begin(imaging) => {
                let scratch = Frame::new(imaging.renderer.geometry());
                scan = Some((imaging, scratch));
            }
            ToImager::End => scan = None,
            ToImager::Acquire(req) => {
                let Some((im, scratch)) = scan.as_mut().filter(|(i, _)| i.scan_id == req.scan_id)
                else {
                    continue;
                };
                let truth = im.renderer.render(req.t, &req.pose, req.force_n, scratch);
                let detection = im.detector.detect(scratch);
                let buffer = if wait_for_buffers {
                    pool.recv_timeout(Duration::from_secs(2)).ok()
                } else {
                    pool.try_recv().ok()
                };
                let frame = buffer
                    .filter(|b| b.pixels.len() == scratch.pixels.len())
                    .map(|mut b| {
                        b.t = scratch.t;
                        b.pose = scratch.pose;
                        b.width = scratch.width;
                        b.height = scratch.height;
                        b.pixels.copy_from_slice(&scratch.pixels);
                        b
                    });
                let offset_m = im.detector.offset_m(&detection);
                let mut steer = Steer {
                    offset_m,
                    confidence: detection.confidence,
                };
                if let Some(f) = &im.filter {
                    f.filter(req.t, &mut steer);
                }
                let out = Imaged {
                    req,
                    steer,
                    offset_m,
                    depth_m: im.detector.depth_m(&detection),
                    confident: detection.is_confident(im.detector.threshold()),
                    detection,
                    true_offset_m: truth
                        .process
                        .filter(|p| p.visibility > 0.5)
                        .map(|p| p.offset_m),
                    frame,
                };
                if results.send(out).is_err() {
                    return;
                }
            }
        }
    }
}
