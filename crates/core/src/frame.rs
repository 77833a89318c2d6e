//! RGB-D frames.

use crate::error::{Error, Result};
use crate::image::{DepthImage, RgbImage};

/// One registered colour and depth pair, with its capture time.
///
/// Colour and depth have the same size, and pixel `(x, y)` of one corresponds to pixel
/// `(x, y)` of the other (the sensor driver registers them).
#[derive(Debug, Clone, PartialEq)]
pub struct RgbdFrame {
    /// Capture time in seconds (TUM: the colour image's timestamp).
    pub timestamp_s: f64,
    /// The colour image.
    pub rgb: RgbImage,
    /// The depth image in metres; 0 or NaN where there is no measurement.
    pub depth_m: DepthImage,
}

impl RgbdFrame {
    /// A frame; fails if colour and depth differ in size.
    pub fn new(timestamp_s: f64, rgb: RgbImage, depth_m: DepthImage) -> Result<Self> {
        if rgb.dimensions() != depth_m.dimensions() {
            return Err(Error::InvalidArgument(format!(
                "colour is {}x{} but depth is {}x{}",
                rgb.width(),
                rgb.height(),
                depth_m.width(),
                depth_m.height()
            )));
        }
        Ok(Self {
            timestamp_s,
            rgb,
            depth_m,
        })
    }

    /// Width in pixels.
    pub fn width(&self) -> u32 {
        self.rgb.width()
    }

    /// Height in pixels.
    pub fn height(&self) -> u32 {
        self.rgb.height()
    }
}
