//! The ROS messages an RGB-D recording holds, decoded from either encoding: ROS 1's own
//! serialisation (bags, and MCAP channels with `ros1` encoding) through
//! `roslibrust_serde_rosmsg`, and ROS 2's CDR (MCAP channels with `cdr` encoding) through
//! `cdr`. The field layouts are those of `sensor_msgs` and `tf2_msgs`; the two encodings
//! differ only in the header (ROS 1 has a sequence number, ROS 2 a signed second).

use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use serde_bytes::ByteBuf;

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

#[cfg(test)]
mod tests {
    use std::path::Path;

    use super::*;
    use crate::io::recording::pixels::to_depth;

    fn ros1<T: Serialize>(value: &T) -> Vec<u8> {
        let mut bytes = Vec::new();
        roslibrust_serde_rosmsg::to_writer_skip_length(&mut bytes, value).unwrap();
        bytes
    }

    fn cdr_le<T: Serialize>(value: &T) -> Vec<u8> {
        cdr::serialize::<_, _, cdr::CdrLe>(value, cdr::Infinite).unwrap()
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
