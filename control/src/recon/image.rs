//! Small raster helpers: 8-bit grey and RGB images, PNG in and out, lines and a tiny bitmap font for
//! the annotated coronal image.

use std::io::{BufReader, BufWriter, Cursor};
use std::path::{Path, PathBuf};

/// Why an image could not be encoded, written or decoded.
#[derive(Debug, thiserror::Error)]
pub enum ImageError {
    #[error("image buffer of {len} bytes is not {width}×{height}×{channels}")]
    BufferSize {
        len: usize,
        width: usize,
        height: usize,
        channels: usize,
    },
    #[error("{0} channels are not supported")]
    Channels(usize),
    /// The PNG encoder's reason.
    #[error("{0}")]
    Encode(#[from] png::EncodingError),
    #[error("{}: {source}", .path.display())]
    Write {
        path: PathBuf,
        source: std::io::Error,
    },
    /// The PNG decoder's reason.
    #[error("{0}")]
    Decode(#[from] png::DecodingError),
    #[error("not an 8-bit grey image ({color:?}, {depth:?})")]
    NotGrey {
        color: png::ColorType,
        depth: png::BitDepth,
    },
    #[error("image too large")]
    TooLarge,
    #[error("unexpected decoded size")]
    DecodedSize,
}

/// Encodes an 8-bit image (`channels` 1 = grey, 3 = RGB) as PNG.
pub fn encode_png(
    width: usize,
    height: usize,
    channels: usize,
    data: &[u8],
    fast: bool,
) -> Result<Vec<u8>, ImageError> {
    if data.len() != width * height * channels {
        return Err(ImageError::BufferSize {
            len: data.len(),
            width,
            height,
            channels,
        });
    }
    let mut out = Vec::with_capacity(data.len() / 2 + 1024);
    {
        let mut enc = png::Encoder::new(
            BufWriter::new(Cursor::new(&mut out)),
            width as u32,
            height as u32,
        );
        enc.set_color(match channels {
            1 => png::ColorType::Grayscale,
            3 => png::ColorType::Rgb,
            _ => return Err(ImageError::Channels(channels)),
        });
        enc.set_depth(png::BitDepth::Eight);
        enc.set_compression(if fast {
            png::Compression::Fast
        } else {
            png::Compression::Balanced
        });
        let mut w = enc.write_header()?;
        w.write_image_data(data)?;
        w.finish()?;
    }
    Ok(out)
}

/// Writes an 8-bit image as a PNG file.
pub fn write_png(
    path: &Path,
    width: usize,
    height: usize,
    channels: usize,
    data: &[u8],
) -> Result<(), ImageError> {
    let bytes = encode_png(width, height, channels, data, false)?;
    std::fs::write(path, bytes).map_err(|source| ImageError::Write {
        path: path.to_path_buf(),
        source,
    })
}

/// Decodes an 8-bit grey PNG into `buf` (resized to `width × height`); returns `(width, height)`.
pub fn decode_grey_png(bytes: &[u8], buf: &mut Vec<u8>) -> Result<(usize, usize), ImageError> {
    let dec = png::Decoder::new(BufReader::new(Cursor::new(bytes)));
    let mut reader = dec.read_info()?;
    let info = reader.info();
    if info.color_type != png::ColorType::Grayscale || info.bit_depth != png::BitDepth::Eight {
        return Err(ImageError::NotGrey {
            color: info.color_type,
            depth: info.bit_depth,
        });
    }
    let (w, h) = (info.width as usize, info.height as usize);
    let size = reader.output_buffer_size().ok_or(ImageError::TooLarge)?;
    buf.clear();
    buf.resize(size, 0);
    let out = reader.next_frame(buf)?;
    if out.buffer_size() != w * h {
        return Err(ImageError::DecodedSize);
    }
    buf.truncate(w * h);
    Ok((w, h))
}

/// An RGB canvas.
#[derive(Debug, Clone)]
pub struct Rgb {
    pub width: usize,
    pub height: usize,
    pub data: Vec<u8>,
}

impl Rgb {
    /// A canvas from a grey image, scaled up by an integer `scale`.
    pub fn from_grey(width: usize, height: usize, grey: &[u8], scale: usize) -> Self {
        let s = scale.max(1);
        let (w, h) = (width * s, height * s);
        let mut data = vec![0; w * h * 3];
        for y in 0..h {
            for x in 0..w {
                let g = grey.get((y / s) * width + x / s).copied().unwrap_or(0);
                let o = (y * w + x) * 3;
                data[o] = g;
                data[o + 1] = g;
                data[o + 2] = g;
            }
        }
        Self {
            width: w,
            height: h,
            data,
        }
    }

    pub fn put(&mut self, x: i64, y: i64, c: [u8; 3]) {
        if x >= 0 && y >= 0 && (x as usize) < self.width && (y as usize) < self.height {
            let o = (y as usize * self.width + x as usize) * 3;
            self.data[o..o + 3].copy_from_slice(&c);
        }
    }

    /// A line of a given thickness (pixels) from `(x0, y0)` to `(x1, y1)`.
    pub fn line(&mut self, x0: f64, y0: f64, x1: f64, y1: f64, thick: i64, c: [u8; 3]) {
        let n = ((x1 - x0).abs().max((y1 - y0).abs()).ceil() as usize).max(1);
        let r = thick / 2;
        for k in 0..=n {
            let t = k as f64 / n as f64;
            let (x, y) = (x0 + (x1 - x0) * t, y0 + (y1 - y0) * t);
            for dy in -r..=r {
                for dx in -r..=r {
                    self.put(x.round() as i64 + dx, y.round() as i64 + dy, c);
                }
            }
        }
    }

    /// Text in a 3 × 5 bitmap font scaled by `scale`, top-left at `(x, y)`; characters outside the
    /// font are drawn as blanks.
    pub fn text(&mut self, x: i64, y: i64, s: &str, scale: i64, c: [u8; 3]) {
        let mut cx = x;
        for ch in s.chars() {
            let g = glyph(ch);
            for (row, bits) in g.iter().enumerate() {
                for col in 0..3 {
                    if bits & (0b100 >> col) != 0 {
                        for dy in 0..scale {
                            for dx in 0..scale {
                                self.put(
                                    cx + col as i64 * scale + dx,
                                    y + row as i64 * scale + dy,
                                    c,
                                );
                            }
                        }
                    }
                }
            }
            cx += 4 * scale;
        }
    }
}

/// Rows of a 3 × 5 glyph, the high bit of three on the left.
fn glyph(c: char) -> [u8; 5] {
    match c.to_ascii_uppercase() {
        '0' => [7, 5, 5, 5, 7],
        '1' => [2, 6, 2, 2, 7],
        '2' => [7, 1, 7, 4, 7],
        '3' => [7, 1, 7, 1, 7],
        '4' => [5, 5, 7, 1, 1],
        '5' => [7, 4, 7, 1, 7],
        '6' => [7, 4, 7, 5, 7],
        '7' => [7, 1, 1, 2, 2],
        '8' => [7, 5, 7, 5, 7],
        '9' => [7, 5, 7, 1, 7],
        '.' => [0, 0, 0, 0, 2],
        '-' => [0, 0, 7, 0, 0],
        ':' => [0, 2, 0, 2, 0],
        '/' => [1, 1, 2, 4, 4],
        'A' => [2, 5, 7, 5, 5],
        'C' => [7, 4, 4, 4, 7],
        'D' => [6, 5, 5, 5, 6],
        'E' => [7, 4, 6, 4, 7],
        'G' => [7, 4, 5, 5, 7],
        'H' => [5, 5, 7, 5, 5],
        'I' => [7, 2, 2, 2, 7],
        'L' => [4, 4, 4, 4, 7],
        'M' => [5, 7, 7, 5, 5],
        'N' => [6, 5, 5, 5, 5],
        'O' => [7, 5, 5, 5, 7],
        'P' => [7, 5, 7, 4, 4],
        'R' => [6, 5, 6, 5, 5],
        'S' => [7, 4, 7, 1, 7],
        'T' => [7, 2, 2, 2, 2],
        'U' => [5, 5, 5, 5, 7],
        'X' => [5, 5, 2, 5, 5],
        _ => [0, 0, 0, 0, 0],
    }
}

/// CRC-32 (IEEE 802.3, as zlib and PNG use) of a byte slice.
pub fn crc32(data: &[u8]) -> u32 {
    static TABLE: std::sync::OnceLock<[u32; 256]> = std::sync::OnceLock::new();
    let t = TABLE.get_or_init(|| {
        let mut t = [0u32; 256];
        for (i, e) in t.iter_mut().enumerate() {
            let mut c = i as u32;
            for _ in 0..8 {
                c = if c & 1 != 0 {
                    0xEDB8_8320 ^ (c >> 1)
                } else {
                    c >> 1
                };
            }
            *e = c;
        }
        t
    });
    let mut c = 0xFFFF_FFFFu32;
    for &b in data {
        c = t[((c ^ b as u32) & 0xFF) as usize] ^ (c >> 8);
    }
    c ^ 0xFFFF_FFFF
}
