//! Frame sources (`--source`): `images:DIR`, `stdin`, and with the cargo feature
//! `camera`, `video:PATH` and `camera:INDEX` through OpenCV's VideoCapture.
//!
//! stdin framing (so a simulator or another process can feed frames): every frame is a
//! 12-byte header — the ASCII magic `MLF1`, then width and height as little-endian u32 —
//! followed by width * height * 3 bytes of RGB (row-major, channels last). A frame with
//! depth (for `rgbd-sensor` artifacts) has the magic `MLD1` and, after the RGB, width *
//! height little-endian float32 depths in metres (0 = no return). Frames must have the
//! artifact's size: a producer that renders should render at that size. End of input ends
//! the run.

use std::io::Read;
use std::path::{Path, PathBuf};

use crate::frame::Frame;

/// OpenCV VideoCapture sources; the one module that imports OpenCV.
#[cfg(feature = "camera")]
pub mod camera;

pub const STDIN_MAGIC: &[u8; 4] = b"MLF1";
/// A frame with depth after its RGB.
pub const STDIN_MAGIC_DEPTH: &[u8; 4] = b"MLD1";

#[derive(Debug, thiserror::Error)]
pub enum SourceError {
    #[error("unknown source {0:?}: use images:DIR, video:PATH, camera:INDEX or stdin")]
    Spec(String),
    #[error("{0}: no png/jpg images in the directory")]
    EmptyDir(PathBuf),
    #[error("{path}: cannot read the directory: {source}")]
    Dir { path: PathBuf, source: std::io::Error },
    #[error("{path}: unreadable image: {detail}")]
    Image { path: PathBuf, detail: String },
    #[error("stdin: {0}")]
    Stdin(String),
    #[error("stdin: frame {index} is {width}x{height}, the artifact takes {want_w}x{want_h}")]
    StdinSize {
        index: u64,
        width: u32,
        height: u32,
        want_w: u32,
        want_h: u32,
    },
    #[error("{0}")]
    Camera(String),
    #[error("source '{0}' needs monolift-runtime built with `--features camera` (OpenCV)")]
    NotBuilt(String),
}

/// Where frames come from. `next` blocks until a frame is there; `Ok(None)` is the end
/// of a finite source. A live source (camera) keeps only its newest frame and reports
/// how many it dropped.
pub trait FrameSource: Send {
    fn next(&mut self) -> Result<Option<Frame>, SourceError>;
    /// Frames the source discarded because a newer one arrived before they were used.
    fn dropped(&self) -> u64 {
        0
    }
    /// A live source: a failed read may be retried.
    fn is_live(&self) -> bool {
        false
    }
}

/// Parse `--source`. `size` is the artifact's (width, height), for stdin's check.
pub fn open(spec: &str, size: (u32, u32)) -> Result<Box<dyn FrameSource>, SourceError> {
    if spec == "stdin" {
        return Ok(Box::new(StdinSource::new(Box::new(std::io::stdin()), size)));
    }
    let (kind, arg) = spec.split_once(':').ok_or_else(|| SourceError::Spec(spec.into()))?;
    match kind {
        "images" => Ok(Box::new(ImageDir::open(Path::new(arg))?)),
        #[cfg(feature = "camera")]
        "video" => Ok(Box::new(camera::CaptureSource::video(arg)?)),
        #[cfg(feature = "camera")]
        "camera" => Ok(Box::new(camera::CaptureSource::camera(arg)?)),
        #[cfg(not(feature = "camera"))]
        "video" | "camera" => Err(SourceError::NotBuilt(spec.into())),
        _ => Err(SourceError::Spec(spec.into())),
    }
}

/// `images:DIR`: png/jpg files in name order.
pub struct ImageDir {
    files: Vec<PathBuf>,
    next: usize,
}

impl ImageDir {
    pub fn open(dir: &Path) -> Result<ImageDir, SourceError> {
        let rd = std::fs::read_dir(dir).map_err(|source| SourceError::Dir {
            path: dir.into(),
            source,
        })?;
        let mut files: Vec<PathBuf> = rd
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| {
                let ext = p.extension().and_then(|e| e.to_str()).map(str::to_ascii_lowercase);
                matches!(ext.as_deref(), Some("png" | "jpg" | "jpeg"))
            })
            .collect();
        files.sort();
        if files.is_empty() {
            return Err(SourceError::EmptyDir(dir.into()));
        }
        Ok(ImageDir { files, next: 0 })
    }
}

impl FrameSource for ImageDir {
    fn next(&mut self) -> Result<Option<Frame>, SourceError> {
        let Some(path) = self.files.get(self.next).cloned() else {
            return Ok(None);
        };
        self.next += 1;
        let img = image::open(&path).map_err(|e| SourceError::Image {
            path: path.clone(),
            detail: e.to_string(),
        })?;
        let rgb = img.to_rgb8();
        let (w, h) = rgb.dimensions();
        Ok(Some(Frame::new(w, h, rgb.into_raw())))
    }
}

/// `stdin`: the framing in the module docs.
pub struct StdinSource {
    input: Box<dyn Read + Send>,
    size: (u32, u32),
    index: u64,
}

impl StdinSource {
    pub fn new(input: Box<dyn Read + Send>, size: (u32, u32)) -> StdinSource {
        StdinSource { input, size, index: 0 }
    }
}

/// Fill `buf`; `Ok(false)` on a clean end of input before the first byte.
fn read_full(r: &mut dyn Read, buf: &mut [u8]) -> std::io::Result<bool> {
    let mut got = 0;
    while got < buf.len() {
        match r.read(&mut buf[got..]) {
            Ok(0) if got == 0 => return Ok(false),
            Ok(0) => {
                return Err(std::io::Error::new(
                    std::io::ErrorKind::UnexpectedEof,
                    format!("truncated after {got} of {} bytes", buf.len()),
                ))
            }
            Ok(n) => got += n,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(true)
}

impl FrameSource for StdinSource {
    fn next(&mut self) -> Result<Option<Frame>, SourceError> {
        let mut header = [0u8; 12];
        if !read_full(&mut *self.input, &mut header)
            .map_err(|e| SourceError::Stdin(format!("frame {}: header: {e}", self.index)))?
        {
            return Ok(None);
        }
        let with_depth = match &header[..4] {
            m if m == STDIN_MAGIC => false,
            m if m == STDIN_MAGIC_DEPTH => true,
            m => {
                return Err(SourceError::Stdin(format!(
                    "frame {}: bad magic {:?} (expected \"MLF1\" or \"MLD1\")",
                    self.index, m
                )))
            }
        };
        let w = u32::from_le_bytes(header[4..8].try_into().unwrap());
        let h = u32::from_le_bytes(header[8..12].try_into().unwrap());
        if (w, h) != self.size {
            return Err(SourceError::StdinSize {
                index: self.index,
                width: w,
                height: h,
                want_w: self.size.0,
                want_h: self.size.1,
            });
        }
        let mut rgb = vec![0u8; (w * h * 3) as usize];
        if !read_full(&mut *self.input, &mut rgb)
            .map_err(|e| SourceError::Stdin(format!("frame {}: pixels: {e}", self.index)))?
        {
            return Err(SourceError::Stdin(format!(
                "frame {}: header without pixels",
                self.index
            )));
        }
        let mut frame = Frame::new(w, h, rgb);
        if with_depth {
            let mut bytes = vec![0u8; (w * h * 4) as usize];
            if !read_full(&mut *self.input, &mut bytes)
                .map_err(|e| SourceError::Stdin(format!("frame {}: depth: {e}", self.index)))?
            {
                return Err(SourceError::Stdin(format!(
                    "frame {}: MLD1 frame without depth",
                    self.index
                )));
            }
            frame = frame.with_depth(
                bytes
                    .chunks_exact(4)
                    .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                    .collect(),
            );
        }
        self.index += 1;
        Ok(Some(frame))
    }
}

/// Encode one frame in the stdin framing (for producers and tests): `MLD1` with its
/// depth when it has one, else `MLF1`.
pub fn encode_stdin_frame(f: &Frame) -> Vec<u8> {
    let mut b = Vec::with_capacity(12 + f.rgb.len() + f.depth.as_ref().map_or(0, |d| 4 * d.len()));
    b.extend_from_slice(if f.depth.is_some() {
        STDIN_MAGIC_DEPTH
    } else {
        STDIN_MAGIC
    });
    b.extend_from_slice(&f.width.to_le_bytes());
    b.extend_from_slice(&f.height.to_le_bytes());
    b.extend_from_slice(&f.rgb);
    if let Some(d) = &f.depth {
        for x in d {
            b.extend_from_slice(&x.to_le_bytes());
        }
    }
    b
}
