//! Reading and writing colour, depth and label images.
//!
//! Colour: any PNG or JPEG the `image` crate decodes, converted to 8-bit RGB.
//! Depth: 16-bit greyscale PNG of raw sensor units, divided by a depth factor (units per
//! metre) on reading; anything else is refused with [`Error::DepthNotSixteenBit`].
//! Labels: 16-bit or 8-bit greyscale PNG of class ids.

use std::io::Cursor;
use std::path::Path;

use image::{DynamicImage, ImageReader};

use crate::error::{Error, Result};
use crate::image::{DepthImage, Image, LabelImage, RgbImage};
use crate::io::text::write_atomic;

fn decode(path: &Path) -> Result<DynamicImage> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    decode_bytes(bytes, path)
}

/// Decodes a PNG or JPEG held in memory; `path` names it in errors.
fn decode_bytes(bytes: Vec<u8>, path: &Path) -> Result<DynamicImage> {
    if bytes.is_empty() {
        return Err(Error::Decode {
            path: path.to_path_buf(),
            message: "the file is empty".into(),
        });
    }
    let reader = ImageReader::new(Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| Error::io(path, e))?;
    if reader.format().is_none() {
        return Err(Error::Decode {
            path: path.to_path_buf(),
            message: "not a PNG or JPEG image".into(),
        });
    }
    reader.decode().map_err(|e| Error::Decode {
        path: path.to_path_buf(),
        message: e.to_string(),
    })
}

fn color_type_name(img: &DynamicImage) -> String {
    format!("{:?}", img.color())
}

/// Reads a colour image as 8-bit RGB (grey is replicated, alpha dropped, 16-bit rounded).
pub fn read_rgb(path: impl AsRef<Path>) -> Result<RgbImage> {
    let path = path.as_ref();
    Ok(match decode(path)? {
        DynamicImage::ImageRgb8(img) => img.into(),
        other => other.to_rgb8().into(),
    })
}

/// Decodes a PNG or JPEG held in memory as 8-bit RGB, as [`read_rgb`] does a file; `name`
/// says in errors where the bytes came from.
pub(crate) fn decode_rgb(bytes: Vec<u8>, name: &Path) -> Result<RgbImage> {
    Ok(match decode_bytes(bytes, name)? {
        DynamicImage::ImageRgb8(img) => img.into(),
        other => other.to_rgb8().into(),
    })
}

/// Reads a 16-bit depth PNG as raw sensor units.
pub fn read_depth_raw(path: impl AsRef<Path>) -> Result<Image<u16>> {
    let path = path.as_ref();
    sixteen_bit(decode(path)?, path)
}

/// Decodes a 16-bit greyscale PNG held in memory as raw sensor units; `name` says in errors
/// where the bytes came from.
pub(crate) fn decode_depth_raw(bytes: Vec<u8>, name: &Path) -> Result<Image<u16>> {
    sixteen_bit(decode_bytes(bytes, name)?, name)
}

fn sixteen_bit(image: DynamicImage, path: &Path) -> Result<Image<u16>> {
    match image {
        DynamicImage::ImageLuma16(img) => {
            let (w, h) = img.dimensions();
            Image::from_vec(w, h, img.into_raw())
        }
        other => Err(Error::DepthNotSixteenBit {
            path: path.to_path_buf(),
            found: color_type_name(&other),
        }),
    }
}

/// Reads a 16-bit depth PNG and converts it to metres with `depth_factor` units per metre.
pub fn read_depth(path: impl AsRef<Path>, depth_factor: f32) -> Result<DepthImage> {
    let raw = read_depth_raw(path)?;
    DepthImage::from_raw_u16(raw.width(), raw.height(), raw.as_slice(), depth_factor)
}

/// Reads a label image: a 16-bit or 8-bit greyscale PNG of ids, or an 8-bit palette PNG whose
/// palette indices are the ids (as NYUv2's and PASCAL VOC's label files are stored; the colours
/// are ignored).
pub fn read_labels(path: impl AsRef<Path>) -> Result<LabelImage> {
    let path = path.as_ref();
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    if let Some(labels) = palette_indices(&bytes, path)? {
        return Ok(labels);
    }
    match decode_bytes(bytes, path)? {
        DynamicImage::ImageLuma16(img) => Ok(img.into()),
        DynamicImage::ImageLuma8(img) => {
            let (w, h) = img.dimensions();
            Image::from_vec(w, h, img.into_raw().into_iter().map(u16::from).collect())
        }
        other => Err(Error::Format {
            path: path.to_path_buf(),
            message: format!(
                "a label image must be 8- or 16-bit greyscale, but this one is {}",
                color_type_name(&other)
            ),
        }),
    }
}

/// A palette PNG's indices, undecoded by its palette; `None` for any other file (which the
/// general decoder then reads, or names what is wrong with).
fn palette_indices(bytes: &[u8], path: &Path) -> Result<Option<LabelImage>> {
    if !bytes.starts_with(b"\x89PNG\r\n\x1a\n") {
        return Ok(None);
    }
    let mut decoder = png::Decoder::new(std::io::Cursor::new(bytes));
    decoder.set_transformations(png::Transformations::IDENTITY);
    let Ok(mut reader) = decoder.read_info() else {
        return Ok(None);
    };
    let info = reader.info();
    if info.color_type != png::ColorType::Indexed {
        return Ok(None);
    }
    let (w, h, depth) = (info.width, info.height, info.bit_depth);
    if depth != png::BitDepth::Eight {
        return Err(Error::Format {
            path: path.to_path_buf(),
            message: format!(
                "a palette label image of {} bits a pixel; pvmap reads 8-bit palettes",
                depth as u8
            ),
        });
    }
    let failed = |message: String| Error::Decode {
        path: path.to_path_buf(),
        message,
    };
    let size = reader
        .output_buffer_size()
        .ok_or_else(|| failed(format!("a {w}x{h} image is too large")))?;
    let mut buf = vec![0u8; size];
    let frame = reader
        .next_frame(&mut buf)
        .map_err(|e| failed(e.to_string()))?;
    let line = frame.line_size;
    let mut ids = Vec::with_capacity(w as usize * h as usize);
    for row in buf[..frame.buffer_size()].chunks_exact(line.max(1)) {
        ids.extend(row[..w as usize].iter().map(|&v| u16::from(v)));
    }
    Image::from_vec(w, h, ids).map(Some)
}

/// Encodes PNGs with fast compression and adaptive filtering: about 3× faster to write than
/// the default level, for files ~10 % larger; every PNG reader decodes them.
fn encode_png(path: &Path, img: DynamicImage) -> Result<()> {
    use image::codecs::png::{CompressionType, FilterType, PngEncoder};
    let mut bytes = Vec::new();
    let encoder =
        PngEncoder::new_with_quality(&mut bytes, CompressionType::Fast, FilterType::Adaptive);
    img.write_with_encoder(encoder)
        .map_err(|e| Error::format(path, format!("cannot encode PNG: {e}")))?;
    write_atomic(path, &bytes)
}

/// Writes an 8-bit RGB PNG.
pub fn write_rgb_png(path: impl AsRef<Path>, rgb: &RgbImage) -> Result<()> {
    encode_png(path.as_ref(), DynamicImage::ImageRgb8(rgb.into()))
}

/// Writes a 16-bit depth PNG with `depth_factor` units per metre (invalid depth → 0).
pub fn write_depth_png(
    path: impl AsRef<Path>,
    depth_m: &DepthImage,
    depth_factor: f32,
) -> Result<()> {
    let raw = depth_m.to_raw_u16(depth_factor);
    let buffer = image::ImageBuffer::from_raw(depth_m.width(), depth_m.height(), raw)
        .ok_or_else(|| Error::InvalidArgument("depth buffer has the wrong size".into()))?;
    encode_png(path.as_ref(), DynamicImage::ImageLuma16(buffer))
}

/// Writes a 16-bit label PNG.
pub fn write_labels_png(path: impl AsRef<Path>, labels: &LabelImage) -> Result<()> {
    encode_png(path.as_ref(), DynamicImage::ImageLuma16(labels.into()))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A palette PNG of `indices` (`bits` a pixel; packed rows) with a palette whose colours
    /// are not the indices.
    fn palette_png(w: u32, h: u32, bits: png::BitDepth, rows: &[u8]) -> Vec<u8> {
        let mut out = Vec::new();
        let mut encoder = png::Encoder::new(&mut out, w, h);
        encoder.set_color(png::ColorType::Indexed);
        encoder.set_depth(bits);
        encoder.set_palette(
            (0..=255u8)
                .flat_map(|i| [255 - i, i / 2, 7])
                .collect::<Vec<_>>(),
        );
        let mut writer = encoder.write_header().unwrap();
        writer.write_image_data(rows).unwrap();
        writer.finish().unwrap();
        out
    }

    #[test]
    fn palette_label_images_read_as_their_indices() {
        // Expect: an 8-bit palette PNG gives its indices (255 included), not its colours; a
        // 4-bit one is an error naming the file.
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("label.png");
        let indices = [0u8, 1, 39, 255, 12, 3];
        std::fs::write(&path, palette_png(3, 2, png::BitDepth::Eight, &indices)).unwrap();
        let labels = read_labels(&path).unwrap();
        assert_eq!(labels.dimensions(), (3, 2));
        assert_eq!(labels.as_slice(), &[0, 1, 39, 255, 12, 3]);
        let four = dir.path().join("four.png");
        std::fs::write(&four, palette_png(2, 1, png::BitDepth::Four, &[0x12])).unwrap();
        let err = read_labels(&four).unwrap_err().to_string();
        assert!(err.contains("four.png") && err.contains("4 bits"), "{err}");
    }
}
