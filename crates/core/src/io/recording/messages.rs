//! The ROS messages an RGB-D recording holds, decoded from either encoding: ROS 1's own
//! serialisation (bags, and MCAP channels with `ros1` encoding) through
//! `roslibrust_serde_rosmsg`, and ROS 2's CDR (MCAP channels with `cdr` encoding) through
//! `cdr`. The field layouts are those of `sensor_msgs` and `tf2_msgs`; the two encodings
//! differ only in the header (ROS 1 has a sequence number, ROS 2 a signed second).

use std::path::Path;

use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use serde_bytes::ByteBuf;

use crate::image::{DepthImage, Image, RgbImage};
use crate::io::images::{decode_depth_raw, decode_rgb};

/// How a channel's messages are serialised.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Encoding {
    /// ROS 1 serialisation: little-endian, unaligned, `u32` lengths.
    Ros1,
    /// ROS 2's CDR: an encapsulation header, then aligned fields.
    Cdr,
}

/// The message types pvmap reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum MessageKind {
    /// `sensor_msgs/Image`.
    Image,
    /// `sensor_msgs/CompressedImage`.
    CompressedImage,
    /// `sensor_msgs/CameraInfo`.
    CameraInfo,
    /// `tf2_msgs/TFMessage` (and ROS 1's older `tf/tfMessage`).
    Transforms,
}

impl MessageKind {
    /// The kind a type name names, in ROS 1 (`sensor_msgs/Image`) or ROS 2
    /// (`sensor_msgs/msg/Image`) spelling.
    pub(crate) fn from_type_name(name: &str) -> Option<Self> {
        match name.replace("/msg/", "/").as_str() {
            "sensor_msgs/Image" => Some(Self::Image),
            "sensor_msgs/CompressedImage" => Some(Self::CompressedImage),
            "sensor_msgs/CameraInfo" => Some(Self::CameraInfo),
            "tf2_msgs/TFMessage" | "tf/tfMessage" => Some(Self::Transforms),
            _ => None,
        }
    }
}

/// `std_msgs/Header`, as both encodings give it.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Header {
    /// The header's stamp in seconds (the sensor's time, not the recorder's).
    pub(crate) stamp_s: f64,
    /// The coordinate frame.
    pub(crate) frame_id: String,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub(crate) struct Ros1Header {
    pub(crate) seq: u32,
    pub(crate) sec: u32,
    pub(crate) nsec: u32,
    pub(crate) frame_id: String,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub(crate) struct Ros2Header {
    pub(crate) sec: i32,
    pub(crate) nanosec: u32,
    pub(crate) frame_id: String,
}

/// Seconds and nanoseconds as the nearest `f64` to their decimal value `sec.nnnnnnnnn`: the
/// number a TUM list holding that stamp parses to, so a recording and a folder of the same
/// frames give the same times to the bit (`sec + nsec * 1e-9` can be an ulp off).
pub(crate) fn seconds(sec: i64, nanosec: u32) -> f64 {
    if sec >= 0 && nanosec < 1_000_000_000 {
        format!("{sec}.{nanosec:09}")
            .parse()
            .unwrap_or(sec as f64 + f64::from(nanosec) * 1e-9)
    } else {
        sec as f64 + f64::from(nanosec) * 1e-9
    }
}

impl From<Ros1Header> for Header {
    fn from(h: Ros1Header) -> Self {
        Self {
            stamp_s: seconds(i64::from(h.sec), h.nsec),
            frame_id: h.frame_id,
        }
    }
}

impl From<Ros2Header> for Header {
    fn from(h: Ros2Header) -> Self {
        Self {
            stamp_s: seconds(i64::from(h.sec), h.nanosec),
            frame_id: h.frame_id,
        }
    }
}

/// `sensor_msgs/Image`, generic over the header.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub(crate) struct ImageMsg<H> {
    pub(crate) header: H,
    pub(crate) height: u32,
    pub(crate) width: u32,
    pub(crate) encoding: String,
    pub(crate) is_bigendian: u8,
    pub(crate) step: u32,
    pub(crate) data: ByteBuf,
}

/// The start of `sensor_msgs/Image`: what topic discovery needs, without copying the pixels.
#[derive(Debug, Deserialize)]
struct ImageHead<H> {
    header: H,
    height: u32,
    width: u32,
    encoding: String,
}

/// `sensor_msgs/CompressedImage`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub(crate) struct CompressedImageMsg<H> {
    pub(crate) header: H,
    pub(crate) format: String,
    pub(crate) data: ByteBuf,
}

#[derive(Debug, Deserialize)]
struct CompressedHead<H> {
    header: H,
    format: String,
}

/// `sensor_msgs/CameraInfo` up to the intrinsic matrix (the rest, rectification and
/// projection for stereo, is not read).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub(crate) struct CameraInfoMsg<H> {
    pub(crate) header: H,
    pub(crate) height: u32,
    pub(crate) width: u32,
    pub(crate) distortion_model: String,
    pub(crate) d: Vec<f64>,
    pub(crate) k: [f64; 9],
}

/// `geometry_msgs/TransformStamped`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub(crate) struct TransformStampedMsg<H> {
    pub(crate) header: H,
    pub(crate) child_frame_id: String,
    /// Translation x, y, z in metres.
    pub(crate) translation: [f64; 3],
    /// Rotation as a quaternion x, y, z, w.
    pub(crate) rotation: [f64; 4],
}

/// `tf2_msgs/TFMessage`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub(crate) struct TfMsg<H> {
    pub(crate) transforms: Vec<TransformStampedMsg<H>>,
}

/// What discovery reads of an image message: its header, size and pixel encoding (or, for a
/// compressed image, its format string).
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct ImageSummary {
    pub(crate) header: Header,
    /// Width and height, where the message says (a compressed image does not).
    pub(crate) size: Option<(u32, u32)>,
    /// `sensor_msgs/Image`'s `encoding`, or `CompressedImage`'s `format`.
    pub(crate) encoding: String,
}

/// A camera's intrinsics as `CameraInfo` gives them.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct CameraInfo {
    pub(crate) header: Header,
    pub(crate) width: u32,
    pub(crate) height: u32,
    pub(crate) distortion_model: String,
    pub(crate) d: Vec<f64>,
    pub(crate) k: [f64; 9],
}

/// One transform of `/tf` or `/tf_static`: `parent_from_child` at `stamp_s`.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Transform {
    pub(crate) stamp_s: f64,
    pub(crate) parent: String,
    pub(crate) child: String,
    pub(crate) translation: [f64; 3],
    /// x, y, z, w.
    pub(crate) rotation: [f64; 4],
}

/// Decodes a whole message: every byte must be used.
fn whole<T1, T2, T>(encoding: Encoding, bytes: &[u8]) -> Result<T, String>
where
    T1: DeserializeOwned + Into<T>,
    T2: DeserializeOwned + Into<T>,
{
    match encoding {
        Encoding::Ros1 => {
            let length = u32::try_from(bytes.len()).map_err(|_| "over 4 GiB".to_string())?;
            roslibrust_serde_rosmsg::from_slice_known_length::<T1>(bytes, length)
                .map(Into::into)
                .map_err(|e| format!("not a valid ROS 1 message of this type ({e})"))
        }
        Encoding::Cdr => cdr_prefix::<T2>(bytes).map(Into::into),
    }
}

/// Decodes the start of a message, ignoring what follows.
fn prefix<T1, T2, T>(encoding: Encoding, bytes: &[u8]) -> Result<T, String>
where
    T1: DeserializeOwned + Into<T>,
    T2: DeserializeOwned + Into<T>,
{
    match encoding {
        Encoding::Ros1 => {
            let length = u32::try_from(bytes.len()).map_err(|_| "over 4 GiB".to_string())?;
            let mut de = roslibrust_serde_rosmsg::Deserializer::new(bytes, length);
            T1::deserialize(&mut de)
                .map(Into::into)
                .map_err(|e| format!("not a valid ROS 1 message of this type ({e})"))
        }
        Encoding::Cdr => cdr_prefix::<T2>(bytes).map(Into::into),
    }
}

/// CDR, bounded by the message's own size so that a forged length cannot allocate more.
fn cdr_prefix<T: DeserializeOwned>(bytes: &[u8]) -> Result<T, String> {
    cdr::deserialize_from::<_, T, _>(bytes, cdr::Bounded(bytes.len() as u64))
        .map_err(|e| format!("not a valid CDR message of this type ({e})"))
}

impl<H: Into<Header>> From<ImageHead<H>> for ImageSummary {
    fn from(m: ImageHead<H>) -> Self {
        Self {
            header: m.header.into(),
            size: Some((m.width, m.height)),
            encoding: m.encoding,
        }
    }
}

impl<H: Into<Header>> From<CompressedHead<H>> for ImageSummary {
    fn from(m: CompressedHead<H>) -> Self {
        Self {
            header: m.header.into(),
            size: None,
            encoding: m.format,
        }
    }
}

impl<H: Into<Header>> From<CameraInfoMsg<H>> for CameraInfo {
    fn from(m: CameraInfoMsg<H>) -> Self {
        Self {
            header: m.header.into(),
            width: m.width,
            height: m.height,
            distortion_model: m.distortion_model,
            d: m.d,
            k: m.k,
        }
    }
}

/// A decoded `Image` message, header converted.
pub(crate) struct RawImage {
    pub(crate) width: u32,
    pub(crate) height: u32,
    pub(crate) encoding: String,
    pub(crate) big_endian: bool,
    pub(crate) step: u32,
    pub(crate) data: Vec<u8>,
}

impl<H> From<ImageMsg<H>> for RawImage {
    fn from(m: ImageMsg<H>) -> Self {
        Self {
            width: m.width,
            height: m.height,
            encoding: m.encoding,
            big_endian: m.is_bigendian != 0,
            step: m.step,
            data: m.data.into_vec(),
        }
    }
}

/// A decoded `CompressedImage` message.
pub(crate) struct Compressed {
    pub(crate) format: String,
    pub(crate) data: Vec<u8>,
}

impl<H> From<CompressedImageMsg<H>> for Compressed {
    fn from(m: CompressedImageMsg<H>) -> Self {
        Self {
            format: m.format,
            data: m.data.into_vec(),
        }
    }
}

struct Transforms(Vec<Transform>);

impl<H: Into<Header>> From<TfMsg<H>> for Transforms {
    fn from(m: TfMsg<H>) -> Self {
        Self(
            m.transforms
                .into_iter()
                .map(|t| {
                    let header: Header = t.header.into();
                    Transform {
                        stamp_s: header.stamp_s,
                        parent: header.frame_id,
                        child: t.child_frame_id,
                        translation: t.translation,
                        rotation: t.rotation,
                    }
                })
                .collect(),
        )
    }
}

/// The header, size and encoding of an image message of `kind`.
pub(crate) fn image_summary(
    kind: MessageKind,
    encoding: Encoding,
    bytes: &[u8],
) -> Result<ImageSummary, String> {
    match kind {
        MessageKind::CompressedImage => {
            prefix::<CompressedHead<Ros1Header>, CompressedHead<Ros2Header>, ImageSummary>(
                encoding, bytes,
            )
        }
        _ => prefix::<ImageHead<Ros1Header>, ImageHead<Ros2Header>, ImageSummary>(encoding, bytes),
    }
}

/// A `CameraInfo` message.
pub(crate) fn camera_info(encoding: Encoding, bytes: &[u8]) -> Result<CameraInfo, String> {
    prefix::<CameraInfoMsg<Ros1Header>, CameraInfoMsg<Ros2Header>, CameraInfo>(encoding, bytes)
}

/// The transforms of a `TFMessage`.
pub(crate) fn transforms(encoding: Encoding, bytes: &[u8]) -> Result<Vec<Transform>, String> {
    whole::<TfMsg<Ros1Header>, TfMsg<Ros2Header>, Transforms>(encoding, bytes).map(|t| t.0)
}

/// The pixels of an image message.
pub(crate) enum Pixels {
    Raw(RawImage),
    Compressed(Compressed),
}

/// Decodes an image message of `kind` (whole).
pub(crate) fn pixels(
    kind: MessageKind,
    encoding: Encoding,
    bytes: &[u8],
) -> Result<Pixels, String> {
    match kind {
        MessageKind::CompressedImage => {
            whole::<CompressedImageMsg<Ros1Header>, CompressedImageMsg<Ros2Header>, Compressed>(
                encoding, bytes,
            )
            .map(Pixels::Compressed)
        }
        _ => whole::<ImageMsg<Ros1Header>, ImageMsg<Ros2Header>, RawImage>(encoding, bytes)
            .map(Pixels::Raw),
    }
}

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

    fn ros1<T: Serialize>(value: &T) -> Vec<u8> {
        let mut bytes = Vec::new();
        roslibrust_serde_rosmsg::to_writer_skip_length(&mut bytes, value).unwrap();
        bytes
    }

    fn cdr_le<T: Serialize>(value: &T) -> Vec<u8> {
        cdr::serialize::<_, _, cdr::CdrLe>(value, cdr::Infinite).unwrap()
    }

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

    /// A ROS 1 header's stamp is seconds plus nanoseconds, and the frame id comes through.
    #[test]
    fn ros1_image_summary_reads_the_header() {
        let msg = ImageMsg {
            header: Ros1Header {
                seq: 7,
                sec: 1_305_031_102,
                nsec: 175_304_000,
                frame_id: "camera_rgb_optical_frame".into(),
            },
            height: 2,
            width: 3,
            encoding: "rgb8".into(),
            is_bigendian: 0,
            step: 9,
            data: ByteBuf::from(vec![0u8; 18]),
        };
        let bytes = ros1(&msg);
        let s = image_summary(MessageKind::Image, Encoding::Ros1, &bytes).unwrap();
        assert!((s.header.stamp_s - 1_305_031_102.175_304).abs() < 1e-6);
        assert_eq!(s.header.frame_id, "camera_rgb_optical_frame");
        assert_eq!((s.size, s.encoding.as_str()), (Some((3, 2)), "rgb8"));
        // The whole message decodes too, and a cut one does not.
        assert!(pixels(MessageKind::Image, Encoding::Ros1, &bytes).is_ok());
        assert!(pixels(
            MessageKind::Image,
            Encoding::Ros1,
            &bytes[..bytes.len() - 1]
        )
        .is_err());
    }

    /// CDR's alignment (a u8 then a u32) is honoured: the fields after it come out intact.
    #[test]
    fn cdr_image_round_trips() {
        let msg = ImageMsg {
            header: Ros2Header {
                sec: 12,
                nanosec: 500_000_000,
                frame_id: "cam".into(),
            },
            height: 1,
            width: 2,
            encoding: "16UC1".into(),
            is_bigendian: 0,
            step: 4,
            data: ByteBuf::from(vec![0xE8, 0x03, 0xD0, 0x07]),
        };
        let bytes = cdr_le(&msg);
        let Pixels::Raw(raw) = pixels(MessageKind::Image, Encoding::Cdr, &bytes).unwrap() else {
            panic!("a raw image")
        };
        let depth = to_depth(Pixels::Raw(raw), 1000.0, Path::new("x")).unwrap();
        assert_eq!(depth.as_slice(), &[1.0, 2.0]);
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

    /// A TF message's transforms come out with parent, child and stamp, in both encodings.
    #[test]
    fn transforms_in_both_encodings() {
        let t1 = TfMsg {
            transforms: vec![TransformStampedMsg {
                header: Ros1Header {
                    seq: 0,
                    sec: 3,
                    nsec: 0,
                    frame_id: "world".into(),
                },
                child_frame_id: "camera".into(),
                translation: [1.0, 2.0, 3.0],
                rotation: [0.0, 0.0, 0.0, 1.0],
            }],
        };
        let t2 = TfMsg {
            transforms: vec![TransformStampedMsg {
                header: Ros2Header {
                    sec: 3,
                    nanosec: 0,
                    frame_id: "world".into(),
                },
                child_frame_id: "camera".into(),
                translation: [1.0, 2.0, 3.0],
                rotation: [0.0, 0.0, 0.0, 1.0],
            }],
        };
        let a = transforms(Encoding::Ros1, &ros1(&t1)).unwrap();
        let b = transforms(Encoding::Cdr, &cdr_le(&t2)).unwrap();
        assert_eq!(a, b);
        assert_eq!(
            (a[0].parent.as_str(), a[0].child.as_str()),
            ("world", "camera")
        );
        assert_eq!(a[0].translation, [1.0, 2.0, 3.0]);
    }

    /// A stamp is the decimal it spells, as a TUM list's text parses; negative seconds still
    /// add their nanoseconds.
    #[test]
    fn stamps_are_their_decimal_value() {
        assert_eq!(seconds(1, 33_333_000), "1.033333".parse::<f64>().unwrap());
        assert_eq!(
            seconds(1_305_031_102, 175_304_000),
            "1305031102.175304".parse::<f64>().unwrap()
        );
        assert_eq!(seconds(-1, 500_000_000), -0.5);
    }

    /// The encodings discovery takes as colour or depth are the ones the decoders read.
    #[test]
    fn readable_encodings() {
        assert!(reads_color("bgr8", false) && reads_color("rgb8; jpeg compressed bgr8", true));
        assert!(!reads_color("bayer_rggb8", false) && !reads_color("16UC1", false));
        assert!(reads_depth("32FC1", false) && reads_depth("16UC1; compressedDepth png", true));
        assert!(!reads_depth("32FC1; compressedDepth rvl", true) && !reads_depth("rgb8", false));
    }

    /// ROS 1 and ROS 2 type names name the same kinds; others are none.
    #[test]
    fn type_names() {
        assert_eq!(
            MessageKind::from_type_name("sensor_msgs/msg/CompressedImage"),
            Some(MessageKind::CompressedImage)
        );
        assert_eq!(
            MessageKind::from_type_name("tf/tfMessage"),
            Some(MessageKind::Transforms)
        );
        assert_eq!(MessageKind::from_type_name("std_msgs/String"), None);
    }
}
