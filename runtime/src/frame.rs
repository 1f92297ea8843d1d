//! Frames: raw RGB bytes, channels last, as a camera delivers them. Frames of another
//! size than the artifact's are resized with bilinear filtering, the same filter the
//! dataset importers use when they resize (`train_py/monolift_train/libero.py`). A frame
//! may carry metric depth from a depth sensor (or the simulator) for the RGB+Depth
//! baseline on sensor depth (`rgbd-sensor` artifacts).

use std::time::Instant;

#[derive(Clone, Debug)]
pub struct Frame {
    pub width: u32,
    pub height: u32,
    /// height * width * 3 bytes, RGB, row-major.
    pub rgb: Vec<u8>,
    /// height * width metres, row-major, registered to `rgb` (0 = no return).
    pub depth: Option<Vec<f32>>,
    /// When the source produced it (for staleness and latency).
    pub captured: Instant,
}

impl Frame {
    pub fn new(width: u32, height: u32, rgb: Vec<u8>) -> Frame {
        debug_assert_eq!(rgb.len(), (width * height * 3) as usize);
        Frame {
            width,
            height,
            rgb,
            depth: None,
            captured: Instant::now(),
        }
    }

    /// This frame with a depth image of its size.
    pub fn with_depth(mut self, depth: Vec<f32>) -> Frame {
        debug_assert_eq!(depth.len(), (self.width * self.height) as usize);
        self.depth = Some(depth);
        self
    }

    /// This frame at `width` x `height` (bilinear; depth nearest-neighbour, so no depth is
    /// invented across edges or from invalid pixels), or itself if it already is.
    pub fn resized(self, width: u32, height: u32) -> Frame {
        if self.width == width && self.height == height {
            return self;
        }
        let img = image::RgbImage::from_raw(self.width, self.height, self.rgb).expect("frame size checked at creation");
        let out = image::imageops::resize(&img, width, height, image::imageops::FilterType::Triangle);
        let depth = self.depth.map(|d| {
            let (sw, sh) = (self.width as usize, self.height as usize);
            let mut out = Vec::with_capacity((width * height) as usize);
            for y in 0..height as usize {
                let sy = ((y * 2 + 1) * sh / (2 * height as usize)).min(sh - 1);
                for x in 0..width as usize {
                    let sx = ((x * 2 + 1) * sw / (2 * width as usize)).min(sw - 1);
                    out.push(d[sy * sw + sx]);
                }
            }
            out
        });
        Frame {
            width,
            height,
            rgb: out.into_raw(),
            depth,
            captured: self.captured,
        }
    }
}
