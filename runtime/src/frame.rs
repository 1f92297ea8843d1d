//! Frames: raw RGB bytes, channels last, as a camera delivers them. Frames of another
//! size than the artifact's are resized with bilinear filtering, the same filter the
//! dataset importers use when they resize (`train_py/monolift_train/libero.py`).

use std::time::Instant;

#[derive(Clone, Debug)]
pub struct Frame {
    pub width: u32,
    pub height: u32,
    /// height * width * 3 bytes, RGB, row-major.
    pub rgb: Vec<u8>,
    /// When the source produced it (for staleness and latency).
    pub captured: Instant,
}

impl Frame {
    pub fn new(width: u32, height: u32, rgb: Vec<u8>) -> Frame {
        debug_assert_eq!(rgb.len(), (width * height * 3) as usize);
        Frame { width, height, rgb, captured: Instant::now() }
    }

    /// This frame at `width` x `height` (bilinear), or itself if it already is.
    pub fn resized(self, width: u32, height: u32) -> Frame {
        if self.width == width && self.height == height {
            return self;
        }
        let img = image::RgbImage::from_raw(self.width, self.height, self.rgb).expect("frame size checked at creation");
        let out = image::imageops::resize(&img, width, height, image::imageops::FilterType::Triangle);
        Frame { width, height, rgb: out.into_raw(), captured: self.captured }
    }
}
