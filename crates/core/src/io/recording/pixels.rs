//! The pixels of an image message as pvmap's images: the `sensor_msgs/Image` encodings it
//! reads (colour rgb8, bgr8, rgba8, bgra8, mono8; depth 16UC1 / mono16 in millimetres and 32FC1 in
//! metres, either byte order) and `CompressedImage` (JPEG / PNG colour, `compressedDepth` PNG), each
//! raw image's rows checked against its size before anything is allocated.

use std::path::Path;

use super::messages::{Pixels, RawImage};
use crate::image::{DepthImage, Image, RgbImage};
use crate::io::images::{decode_depth_raw, decode_rgb};

/// Whether a `sensor_msgs/Image` encoding (or compressed format) holds depth.
pub(crate) fn is_depth_encoding(encoding: &str) -> bool {
    let e = encoding.trim().to_ascii_lowercase();
    e.starts_with("16uc1")
        || e.starts_with("32fc1")
        || e.starts_with("mono16")
        || e.contains("compresseddepth")
}

/// Whether [`to_rgb`] reads an image of this encoding (`compressed`: a `CompressedImage`'s
/// format string).
pub(crate) fn reads_color(encoding: &str, compressed: bool) -> bool {
    let e = encoding.trim().to_ascii_lowercase();
    if is_depth_encoding(&e) {
        return false;
    }
    if compressed {
        e.contains("jpeg") || e.contains("jpg") || e.contains("png")
    } else {
        matches!(
            e.as_str(),
            "rgb8" | "bgr8" | "8uc3" | "rgba8" | "bgra8" | "mono8" | "8uc1"
        )
    }
}

/// Whether [`to_depth`] reads an image of this encoding.
pub(crate) fn reads_depth(encoding: &str, compressed: bool) -> bool {
    let e = encoding.trim().to_ascii_lowercase();
    if compressed {
        e.starts_with("16uc1") && e.contains("compresseddepth") && e.contains("png")
    } else {
        matches!(e.as_str(), "16uc1" | "mono16" | "32fc1")
    }
}

/// The colour encodings [`to_rgb`] reads.
pub(crate) const COLOR_ENCODINGS: &str = "rgb8, bgr8, rgba8, bgra8, mono8, 8UC3 (as bgr8), \
                                          8UC1; compressed JPEG or PNG";
/// The depth encodings [`to_depth`] reads.
pub(crate) const DEPTH_ENCODINGS: &str =
    "16UC1 and mono16 (millimetres), 32FC1 (metres); compressedDepth PNG of 16UC1";

/// The rows of a raw image, checked against its size: `bytes_per_pixel × width` bytes each.
fn rows(image: &RawImage, bytes_per_pixel: usize) -> Result<Vec<&[u8]>, String> {
    let (w, h) = (image.width as usize, image.height as usize);
    let step = image.step as usize;
    if w == 0 || h == 0 {
        return Err(format!("the image is {w}x{h}"));
    }
    // Sizes come from the message: checked, so that a forged one cannot overflow.
    let too_big = || format!("a {w}x{h} {} image is too large", image.encoding);
    let row_bytes = w.checked_mul(bytes_per_pixel).ok_or_else(too_big)?;
    if step < row_bytes {
        return Err(format!(
            "step {step} is shorter than a row of {w} {} pixels ({row_bytes} bytes)",
            image.encoding
        ));
    }
    let needed = step
        .checked_mul(h - 1)
        .and_then(|n| n.checked_add(row_bytes))
        .ok_or_else(too_big)?;
    if image.data.len() < needed {
        return Err(format!(
            "{} bytes of pixels where a {w}x{h} {} image needs {needed}",
            image.data.len(),
            image.encoding
        ));
    }
    Ok((0..h)
        .map(|y| &image.data[y * step..y * step + row_bytes])
        .collect())
}

/// The colour of an image message as 8-bit RGB; `name` says in errors where it came from.
pub(crate) fn to_rgb(pixels: Pixels, name: &Path) -> Result<RgbImage, String> {
    let image = match pixels {
        Pixels::Compressed(c) => {
            if is_depth_encoding(&c.format) {
                return Err(format!(
                    "a compressed depth image ({}) where colour was expected",
                    c.format
                ));
            }
            return decode_rgb(c.data, name).map_err(|e| e.to_string());
        }
        Pixels::Raw(image) => image,
    };
    let encoding = image.encoding.trim().to_ascii_lowercase();
    let (bytes_per_pixel, order): (usize, [usize; 3]) = match encoding.as_str() {
        "rgb8" => (3, [0, 1, 2]),
        "bgr8" | "8uc3" => (3, [2, 1, 0]),
        "rgba8" => (4, [0, 1, 2]),
        "bgra8" => (4, [2, 1, 0]),
        "mono8" | "8uc1" => (1, [0, 0, 0]),
        _ => {
            return Err(format!(
                "colour encoding {:?} is not one pvmap reads ({COLOR_ENCODINGS})",
                image.encoding
            ))
        }
    };
    // Allocated once the rows are known to be in the message.
    let rows = rows(&image, bytes_per_pixel)?;
    let mut data = Vec::with_capacity(image.width as usize * image.height as usize);
    for row in rows {
        data.extend(
            row.chunks_exact(bytes_per_pixel)
                .map(|p| [p[order[0]], p[order[1]], p[order[2]]]),
        );
    }
    Image::from_vec(image.width, image.height, data).map_err(|e| e.to_string())
}

/// The depth of an image message in metres: 16-bit values are divided by
/// `units_per_metre_16bit` (ROS's convention is millimetres, 1000), 32-bit floats are
/// metres. Non-finite and negative values become 0 (no measurement).
pub(crate) fn to_depth(
    pixels: Pixels,
    units_per_metre_16bit: f32,
    name: &Path,
) -> Result<DepthImage, String> {
    let image = match pixels {
        Pixels::Compressed(c) => {
            let format = c.format.to_ascii_lowercase();
            if !format.contains("compresseddepth") {
                return Err(format!(
                    "compressed format {:?} is not depth ({DEPTH_ENCODINGS})",
                    c.format
                ));
            }
            if !format.starts_with("16uc1") || !format.contains("png") {
                return Err(format!(
                    "compressed depth {:?} is not one pvmap reads ({DEPTH_ENCODINGS})",
                    c.format
                ));
            }
            // image_transport's compressedDepth: a 12-byte configuration header, then a PNG.
            let png = c
                .data
                .get(12..)
                .ok_or_else(|| "the compressed depth has no PNG after its header".to_string())?;
            let raw = decode_depth_raw(png.to_vec(), name).map_err(|e| e.to_string())?;
            return DepthImage::from_raw_u16(
                raw.width(),
                raw.height(),
                raw.as_slice(),
                units_per_metre_16bit,
            )
            .map_err(|e| e.to_string());
        }
        Pixels::Raw(image) => image,
    };
    let encoding = image.encoding.trim().to_ascii_lowercase();
    let bytes_per_pixel = match encoding.as_str() {
        "16uc1" | "mono16" => 2,
        "32fc1" => 4,
        _ => {
            return Err(format!(
                "depth encoding {:?} is not one pvmap reads ({DEPTH_ENCODINGS})",
                image.encoding
            ))
        }
    };
    // Allocated once the rows are known to be in the message.
    let rows = rows(&image, bytes_per_pixel)?;
    let mut data = Vec::with_capacity(image.width as usize * image.height as usize);
    match encoding.as_str() {
        "16uc1" | "mono16" => {
            let scale = 1.0 / units_per_metre_16bit;
            for row in rows {
                data.extend(row.chunks_exact(2).map(|b| {
                    let raw = if image.big_endian {
                        u16::from_be_bytes([b[0], b[1]])
                    } else {
                        u16::from_le_bytes([b[0], b[1]])
                    };
                    f32::from(raw) * scale
                }));
            }
        }
        _ => {
            for row in rows {
                data.extend(row.chunks_exact(4).map(|b| {
                    let bytes = [b[0], b[1], b[2], b[3]];
                    let d = if image.big_endian {
                        f32::from_be_bytes(bytes)
                    } else {
                        f32::from_le_bytes(bytes)
                    };
                    if d.is_finite() && d > 0.0 {
                        d
                    } else {
                        0.0
                    }
                }));
            }
        }
    }
    Image::from_vec(image.width, image.height, data).map_err(|e| e.to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn image(encoding: &str, width: u32, height: u32, step: u32, data: Vec<u8>) -> RawImage {
        RawImage {
            width,
            height,
            encoding: encoding.into(),
            big_endian: false,
            step,
            data,
        }
    }

    /// bgr8 is swapped to RGB, rows are read with their step (padding skipped), mono8 is grey.
    #[test]
    fn colour_encodings_give_rgb() {
        let bgr = image("bgr8", 1, 2, 4, vec![1, 2, 3, 99, 4, 5, 6, 99]);
        let rgb = to_rgb(Pixels::Raw(bgr), Path::new("x")).unwrap();
        assert_eq!(rgb.as_slice(), &[[3, 2, 1], [6, 5, 4]]);
        let mono = image("mono8", 2, 1, 2, vec![10, 20]);
        let rgb = to_rgb(Pixels::Raw(mono), Path::new("x")).unwrap();
        assert_eq!(rgb.as_slice(), &[[10, 10, 10], [20, 20, 20]]);
        let rgba = image("rgba8", 1, 1, 4, vec![7, 8, 9, 255]);
        let rgb = to_rgb(Pixels::Raw(rgba), Path::new("x")).unwrap();
        assert_eq!(rgb.as_slice(), &[[7, 8, 9]]);
    }

    /// Too few bytes, a step shorter than a row, and unknown encodings are errors that say so.
    #[test]
    fn bad_images_are_named_errors() {
        let short = image("rgb8", 2, 2, 6, vec![0; 11]);
        let e = to_rgb(Pixels::Raw(short), Path::new("x")).unwrap_err();
        assert!(e.contains("11 bytes") && e.contains("needs 12"), "{e}");
        let step = image("rgb8", 2, 1, 5, vec![0; 6]);
        assert!(to_rgb(Pixels::Raw(step), Path::new("x"))
            .unwrap_err()
            .contains("step 5"));
        let yuv = image("yuv422", 2, 1, 4, vec![0; 4]);
        assert!(to_rgb(Pixels::Raw(yuv), Path::new("x"))
            .unwrap_err()
            .contains("\"yuv422\""));
        let depth = image("rgb8", 1, 1, 3, vec![0; 3]);
        assert!(to_depth(Pixels::Raw(depth), 1000.0, Path::new("x"))
            .unwrap_err()
            .contains("depth encoding \"rgb8\""));
    }

    /// A forged size (4e9 x 4e9 pixels in a few bytes) is an error, not an allocation: the
    /// rows are checked against the message before anything is allocated (found by the
    /// `recording` fuzz target).
    #[test]
    fn forged_sizes_are_refused_before_allocating() {
        let huge = image("32FC1", u32::MAX, u32::MAX, u32::MAX, vec![0; 16]);
        assert!(to_depth(Pixels::Raw(huge), 1000.0, Path::new("x")).is_err());
        let wide = image("rgb8", u32::MAX, 2, 3, vec![0; 16]);
        assert!(to_rgb(Pixels::Raw(wide), Path::new("x")).is_err());
        let tall = image("16UC1", 1, u32::MAX, 2, vec![0; 16]);
        assert!(to_depth(Pixels::Raw(tall), 1000.0, Path::new("x"))
            .unwrap_err()
            .contains("bytes of pixels"));
    }

    /// 32FC1 is metres as they are; NaN and negative readings become 0, big-endian is honoured.
    #[test]
    fn float_depth_is_metres() {
        let mut data = Vec::new();
        for d in [1.25f32, f32::NAN, -1.0] {
            data.extend(d.to_be_bytes());
        }
        let mut img = image("32FC1", 3, 1, 12, data);
        img.big_endian = true;
        let depth = to_depth(Pixels::Raw(img), 1000.0, Path::new("x")).unwrap();
        assert_eq!(depth.as_slice(), &[1.25, 0.0, 0.0]);
    }

    /// The encodings discovery takes as colour or depth are the ones the decoders read.
    #[test]
    fn readable_encodings() {
        assert!(reads_color("bgr8", false) && reads_color("rgb8; jpeg compressed bgr8", true));
        assert!(!reads_color("bayer_rggb8", false) && !reads_color("16UC1", false));
        assert!(reads_depth("32FC1", false) && reads_depth("16UC1; compressedDepth png", true));
        assert!(!reads_depth("32FC1; compressedDepth rvl", true) && !reads_depth("rgb8", false));
    }
}
