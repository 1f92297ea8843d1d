//! OpenCV VideoCapture sources (cargo feature `camera`): `video:PATH` and `camera:INDEX`.
//!
//! A camera is read by its own thread, which keeps only the newest frame: the control
//! loop always acts on the latest image, and every frame replaced before it was used is
//! counted as dropped. A failed read is reported to the loop (which retries a bounded
//! number of times) while the thread tries to reopen the device. A video file is read in
//! order, every frame used, and ends the run at its end.

use std::sync::{Arc, Condvar, Mutex};
use std::time::Duration;

use opencv::core::{Mat, MatTraitConst, MatTraitConstManual};
use opencv::prelude::*;
use opencv::{imgproc, videoio};

use super::{FrameSource, SourceError};
use crate::frame::Frame;

fn to_frame(bgr: &Mat) -> Result<Frame, String> {
    let mut rgb = Mat::default();
    imgproc::cvt_color_def(bgr, &mut rgb, imgproc::COLOR_BGR2RGB).map_err(|e| e.to_string())?;
    let (w, h) = (rgb.cols() as u32, rgb.rows() as u32);
    let bytes = rgb.data_bytes().map_err(|e| e.to_string())?.to_vec();
    if bytes.len() != (w * h * 3) as usize {
        return Err(format!("unexpected frame layout: {} bytes for {w}x{h}", bytes.len()));
    }
    Ok(Frame::new(w, h, bytes))
}

enum Slot {
    Empty,
    Frame(Frame),
    Failed(String),
}

pub struct Mailbox {
    slot: Mutex<(Slot, u64)>,
    ready: Condvar,
}

pub enum CaptureSource {
    Video { cap: videoio::VideoCapture, path: String },
    Camera { mailbox: Arc<Mailbox>, index: i32 },
}

impl CaptureSource {
    pub fn video(path: &str) -> Result<CaptureSource, SourceError> {
        let cap = videoio::VideoCapture::from_file(path, videoio::CAP_ANY)
            .map_err(|e| SourceError::Camera(format!("video {path}: {e}")))?;
        if !cap.is_opened().unwrap_or(false) {
            return Err(SourceError::Camera(format!(
                "video {path}: cannot open (missing file or codec)"
            )));
        }
        Ok(CaptureSource::Video { cap, path: path.into() })
    }

    pub fn camera(index: &str) -> Result<CaptureSource, SourceError> {
        let idx: i32 = index
            .parse()
            .map_err(|_| SourceError::Spec(format!("camera:{index}")))?;
        let open = move || -> Result<videoio::VideoCapture, String> {
            let cap = videoio::VideoCapture::new(idx, videoio::CAP_ANY).map_err(|e| e.to_string())?;
            if cap.is_opened().unwrap_or(false) {
                Ok(cap)
            } else {
                Err(format!("camera {idx}: cannot open the device"))
            }
        };
        let first = open().map_err(SourceError::Camera)?;
        let mailbox = Arc::new(Mailbox {
            slot: Mutex::new((Slot::Empty, 0)),
            ready: Condvar::new(),
        });
        let mb = mailbox.clone();
        std::thread::Builder::new()
            .name(format!("camera-{idx}"))
            .spawn(move || {
                let mut cap = Some(first);
                let mut mat = Mat::default();
                loop {
                    let got = match cap.as_mut() {
                        Some(c) => match c.read(&mut mat) {
                            Ok(true) if !mat.empty() => to_frame(&mat),
                            Ok(_) => Err(format!("camera {idx}: read failed (device lost?)")),
                            Err(e) => Err(format!("camera {idx}: {e}")),
                        },
                        None => Err(format!("camera {idx}: device closed")),
                    };
                    let failed = got.is_err();
                    {
                        let mut s = mb.slot.lock().unwrap();
                        if matches!(s.0, Slot::Frame(_)) && !failed {
                            s.1 += 1; // the previous frame was never used
                        }
                        s.0 = match got {
                            Ok(f) => Slot::Frame(f),
                            Err(e) => Slot::Failed(e),
                        };
                    }
                    mb.ready.notify_one();
                    if failed {
                        std::thread::sleep(Duration::from_millis(200));
                        cap = open().ok();
                    }
                }
            })
            .map_err(|e| SourceError::Camera(format!("camera {idx}: cannot start the capture thread: {e}")))?;
        Ok(CaptureSource::Camera { mailbox, index: idx })
    }
}

impl FrameSource for CaptureSource {
    fn next(&mut self) -> Result<Option<Frame>, SourceError> {
        match self {
            CaptureSource::Video { cap, path } => {
                let mut mat = Mat::default();
                match cap.read(&mut mat) {
                    Ok(true) if !mat.empty() => to_frame(&mat)
                        .map(Some)
                        .map_err(|e| SourceError::Camera(format!("video {path}: {e}"))),
                    Ok(_) => Ok(None),
                    Err(e) => Err(SourceError::Camera(format!("video {path}: {e}"))),
                }
            }
            CaptureSource::Camera { mailbox, index } => {
                let mut s = mailbox.slot.lock().unwrap();
                loop {
                    match std::mem::replace(&mut s.0, Slot::Empty) {
                        Slot::Frame(f) => return Ok(Some(f)),
                        Slot::Failed(e) => return Err(SourceError::Camera(e)),
                        Slot::Empty => {
                            let (g, timeout) = mailbox.ready.wait_timeout(s, Duration::from_secs(2)).unwrap();
                            s = g;
                            if timeout.timed_out() && matches!(s.0, Slot::Empty) {
                                return Err(SourceError::Camera(format!("camera {index}: no frame for 2 s")));
                            }
                        }
                    }
                }
            }
        }
    }

    fn dropped(&self) -> u64 {
        match self {
            CaptureSource::Camera { mailbox, .. } => mailbox.slot.lock().unwrap().1,
            _ => 0,
        }
    }

    fn is_live(&self) -> bool {
        matches!(self, CaptureSource::Camera { .. })
    }
}
