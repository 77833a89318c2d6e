//! Image buffers: colour (RGB u8), depth (metres, f32), labels (u16) and grey (u8).
//!
//! Pixels are stored row-major, `(x, y)` with `x` the column (right) and `y` the row (down),
//! matching the camera convention of [`crate::camera`]. A depth of `0.0` or NaN means
//! "no measurement"; it is never a real zero distance.

use crate::error::{Error, Result};

/// A row-major image of `width × height` pixels of type `T`.
#[derive(Debug, Clone, PartialEq)]
pub struct Image<T> {
    width: u32,
    height: u32,
    data: Vec<T>,
}

/// An 8-bit RGB colour image.
pub type RgbImage = Image<[u8; 3]>;
/// A depth image in metres; `0.0` or NaN marks a pixel without a measurement.
pub type DepthImage = Image<f32>;
/// A per-pixel label image (class or instance ids).
pub type LabelImage = Image<u16>;
/// An 8-bit greyscale (luma) image.
pub type GreyImage = Image<u8>;

impl GreyImage {
    /// Luma (ITU-R BT.601 weights, 8-bit fixed point) of a colour image.
    pub fn from_rgb(rgb: &RgbImage) -> Self {
        let data = rgb
            .data
            .iter()
            .map(|p| {
                ((77 * u32::from(p[0]) + 150 * u32::from(p[1]) + 29 * u32::from(p[2]) + 128) >> 8)
                    as u8
            })
            .collect();
        Self {
            width: rgb.width,
            height: rgb.height,
            data,
        }
    }
}

impl<T: Clone> Image<T> {
    /// The image resized to `width × height` by nearest neighbour with Pillow's indices
    /// ([`crate::resample::nearest_indices`]), as labels are brought back to a frame's size.
    /// An empty image stays empty.
    pub fn resized_nearest(&self, width: u32, height: u32) -> Self {
        if self.data.is_empty() {
            return Self {
                width: 0,
                height: 0,
                data: Vec::new(),
            };
        }
        let xs = crate::resample::nearest_indices(self.width, width);
        let ys = crate::resample::nearest_indices(self.height, height);
        let w = self.width as usize;
        let mut data = Vec::with_capacity(width as usize * height as usize);
        for &y in &ys {
            let row = &self.data[y as usize * w..][..w];
            data.extend(xs.iter().map(|&x| row[x as usize].clone()));
        }
        Self {
            width,
            height,
            data,
        }
    }

    /// An image with every pixel set to `value`.
    pub fn filled(width: u32, height: u32, value: T) -> Self {
        Self {
            width,
            height,
            data: vec![value; width as usize * height as usize],
        }
    }
}

impl<T> Image<T> {
    /// An image whose pixel `(x, y)` is `f(x, y)`, filled row by row.
    pub fn from_fn(width: u32, height: u32, mut f: impl FnMut(u32, u32) -> T) -> Self {
        let mut data = Vec::with_capacity(width as usize * height as usize);
        for y in 0..height {
            for x in 0..width {
                data.push(f(x, y));
            }
        }
        Self {
            width,
            height,
            data,
        }
    }

    /// Wraps row-major pixel data; fails if `data.len() != width * height`.
    pub fn from_vec(width: u32, height: u32, data: Vec<T>) -> Result<Self> {
        let expected = width as usize * height as usize;
        if data.len() != expected {
            return Err(Error::InvalidArgument(format!(
                "image of {width}x{height} needs {expected} pixels, got {}",
                data.len()
            )));
        }
        Ok(Self {
            width,
            height,
            data,
        })
    }

    /// Width in pixels.
    pub fn width(&self) -> u32 {
        self.width
    }

    /// Height in pixels.
    pub fn height(&self) -> u32 {
        self.height
    }

    /// `(width, height)` in pixels.
    pub fn dimensions(&self) -> (u32, u32) {
        (self.width, self.height)
    }

    /// The pixels, row-major.
    pub fn as_slice(&self) -> &[T] {
        &self.data
    }

    /// The pixels, row-major, mutable.
    pub fn as_mut_slice(&mut self) -> &mut [T] {
        &mut self.data
    }

    /// Consumes the image and returns its row-major pixels.
    pub fn into_vec(self) -> Vec<T> {
        self.data
    }

    /// The pixel at column `x`, row `y`, or `None` outside the image.
    pub fn get(&self, x: u32, y: u32) -> Option<&T> {
        if x < self.width && y < self.height {
            self.data.get(y as usize * self.width as usize + x as usize)
        } else {
            None
        }
    }

    /// Mutable access to the pixel at column `x`, row `y`, or `None` outside the image.
    pub fn get_mut(&mut self, x: u32, y: u32) -> Option<&mut T> {
        if x < self.width && y < self.height {
            self.data
                .get_mut(y as usize * self.width as usize + x as usize)
        } else {
            None
        }
    }

    /// Row `y` as a slice, or `None` outside the image.
    pub fn row(&self, y: u32) -> Option<&[T]> {
        if y < self.height {
            let w = self.width as usize;
            self.data.get(y as usize * w..(y as usize + 1) * w)
        } else {
            None
        }
    }

    /// The image's rows, top to bottom.
    pub fn rows(&self) -> std::slice::ChunksExact<'_, T> {
        self.data.chunks_exact(self.width.max(1) as usize)
    }
}

/// Whether a depth value is a measurement (finite and positive).
#[inline]
pub fn is_valid_depth(depth_m: f32) -> bool {
    depth_m.is_finite() && depth_m > 0.0
}

impl DepthImage {
    /// Converts raw sensor units to metres: `depth_m = raw / depth_factor`, with raw 0 → 0.0.
    ///
    /// `depth_factor` is the number of raw units per metre (TUM 5000, Redwood/3DMatch 1000).
    pub fn from_raw_u16(
        width: u32,
        height: u32,
        raw: &[u16],
        depth_factor: f32,
    ) -> Result<DepthImage> {
        if !(depth_factor.is_finite() && depth_factor > 0.0) {
            return Err(Error::InvalidArgument(format!(
                "depth factor must be finite and positive, got {depth_factor}"
            )));
        }
        let scale = 1.0 / depth_factor;
        let data = raw.iter().map(|&v| f32::from(v) * scale).collect();
        Image::from_vec(width, height, data)
    }

    /// Converts metres back to raw sensor units, rounding to the nearest unit.
    ///
    /// Invalid depths become 0; depths beyond the u16 range saturate at `u16::MAX`.
    pub fn to_raw_u16(&self, depth_factor: f32) -> Vec<u16> {
        self.data
            .iter()
            .map(|&d| {
                if is_valid_depth(d) {
                    (d * depth_factor).round().clamp(0.0, f32::from(u16::MAX)) as u16
                } else {
                    0
                }
            })
            .collect()
    }

    /// The fraction of pixels with a valid depth, in `[0, 1]` (0 for an empty image).
    pub fn valid_fraction(&self) -> f64 {
        if self.data.is_empty() {
            return 0.0;
        }
        let valid = self.data.iter().filter(|&&d| is_valid_depth(d)).count();
        valid as f64 / self.data.len() as f64
    }
}

impl From<image::RgbImage> for RgbImage {
    fn from(img: image::RgbImage) -> Self {
        let (width, height) = img.dimensions();
        let data = img
            .as_raw()
            .chunks_exact(3)
            .map(|c| [c[0], c[1], c[2]])
            .collect();
        Self {
            width,
            height,
            data,
        }
    }
}

impl From<&RgbImage> for image::RgbImage {
    fn from(img: &RgbImage) -> Self {
        let raw: Vec<u8> = img.data.iter().flatten().copied().collect();
        // The buffer length is width * height * 3 by construction of `Image`.
        image::RgbImage::from_raw(img.width, img.height, raw)
            .unwrap_or_else(|| image::RgbImage::new(img.width, img.height))
    }
}

/// Single-channel images (labels u16, depth f32, …) convert to and from the `image` crate's
/// greyscale buffers without reinterpretation.
impl<T: image::Primitive> From<image::ImageBuffer<image::Luma<T>, Vec<T>>> for Image<T> {
    fn from(img: image::ImageBuffer<image::Luma<T>, Vec<T>>) -> Self {
        let (width, height) = img.dimensions();
        Self {
            width,
            height,
            data: img.into_raw(),
        }
    }
}

impl<T: image::Primitive> From<&Image<T>> for image::ImageBuffer<image::Luma<T>, Vec<T>> {
    fn from(img: &Image<T>) -> Self {
        // The buffer length is width * height by construction of `Image`.
        image::ImageBuffer::from_raw(img.width, img.height, img.data.clone())
            .unwrap_or_else(|| image::ImageBuffer::new(img.width, img.height))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Raw → metres → raw is exact for every u16 at the TUM factor.
    #[test]
    fn depth_raw_round_trip_is_exact() {
        let raw: Vec<u16> = (0..=u16::MAX).collect();
        let depth = DepthImage::from_raw_u16(256, 256, &raw, 5000.0).unwrap();
        assert_eq!(depth.to_raw_u16(5000.0), raw);
        assert_eq!(*depth.get(1, 0).unwrap(), 1.0 / 5000.0);
    }

    /// NaN, zero and negative depths count as missing.
    #[test]
    fn valid_fraction_ignores_nan_zero_negative() {
        let depth = DepthImage::from_vec(2, 2, vec![1.0, 0.0, f32::NAN, -1.0]).unwrap();
        assert_eq!(depth.valid_fraction(), 0.25);
        assert_eq!(depth.to_raw_u16(1000.0), vec![1000, 0, 0, 0]);
    }

    /// A pixel buffer of the wrong length is refused.
    #[test]
    fn from_vec_checks_length() {
        assert!(Image::from_vec(3, 2, vec![0u16; 5]).is_err());
        assert!(DepthImage::from_raw_u16(1, 1, &[1], 0.0).is_err());
    }

    /// Conversion to and from the `image` crate keeps every pixel.
    #[test]
    fn image_crate_round_trip() {
        let img = RgbImage::from_vec(2, 1, vec![[1, 2, 3], [4, 5, 6]]).unwrap();
        let other: image::RgbImage = (&img).into();
        assert_eq!(other.get_pixel(1, 0).0, [4, 5, 6]);
        assert_eq!(RgbImage::from(other), img);
        let labels = LabelImage::from_vec(1, 2, vec![7, 65535]).unwrap();
        let other: image::ImageBuffer<image::Luma<u16>, Vec<u16>> = (&labels).into();
        assert_eq!(LabelImage::from(other), labels);
        let depth = DepthImage::from_vec(2, 1, vec![1.5, 0.0]).unwrap();
        let other: image::ImageBuffer<image::Luma<f32>, Vec<f32>> = (&depth).into();
        assert_eq!(DepthImage::from(other), depth);
    }
}
