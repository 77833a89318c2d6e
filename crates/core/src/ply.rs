//! PLY point clouds: read and write, ASCII and binary (little- and big-endian).
//!
//! The `vertex` element maps to a [`PointCloud`]: `x y z` (float or double) to positions,
//! `red green blue` (uchar) to colours, every other scalar property to a [`PointProperty`].
//! Other elements (faces, …) are skipped on reading. Positions are held as `f32`; a file
//! with `double` positions is read with rounding to `f32`.

use std::fmt::Write as _;
use std::path::Path;

use nalgebra::Point3;

use crate::cloud::{PointCloud, PointProperty, ScalarKind};
use crate::error::{Error, Result};
use crate::io::text::write_atomic;

/// How a PLY file stores its data.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PlyEncoding {
    /// `format ascii 1.0`
    Ascii,
    /// `format binary_little_endian 1.0`
    BinaryLittleEndian,
    /// `format binary_big_endian 1.0` (read only)
    BinaryBigEndian,
}

#[derive(Debug, Clone)]
enum PropertyType {
    Scalar(ScalarKind),
    List { count: ScalarKind, item: ScalarKind },
}

#[derive(Debug, Clone)]
struct ElementHeader {
    name: String,
    count: usize,
    properties: Vec<(String, PropertyType)>,
}

fn scalar_kind(name: &str) -> Option<ScalarKind> {
    Some(match name {
        "char" | "int8" => ScalarKind::I8,
        "uchar" | "uint8" => ScalarKind::U8,
        "short" | "int16" => ScalarKind::I16,
        "ushort" | "uint16" => ScalarKind::U16,
        "int" | "int32" => ScalarKind::I32,
        "uint" | "uint32" => ScalarKind::U32,
        "float" | "float32" => ScalarKind::F32,
        "double" | "float64" => ScalarKind::F64,
        _ => return None,
    })
}

fn kind_name(kind: ScalarKind) -> &'static str {
    match kind {
        ScalarKind::I8 => "char",
        ScalarKind::U8 => "uchar",
        ScalarKind::I16 => "short",
        ScalarKind::U16 => "ushort",
        ScalarKind::I32 => "int",
        ScalarKind::U32 => "uint",
        ScalarKind::F32 => "float",
        ScalarKind::F64 => "double",
    }
}

/// Parses the header; returns the encoding, the elements and the byte offset of the body.
fn parse_header(bytes: &[u8], path: &Path) -> Result<(PlyEncoding, Vec<ElementHeader>, usize)> {
    const END: &[u8] = b"end_header";
    let mut offset = 0;
    let mut encoding = None;
    let mut elements: Vec<ElementHeader> = Vec::new();
    let mut line_no = 0;
    loop {
        let rest = &bytes[offset..];
        let Some(nl) = rest.iter().position(|&b| b == b'\n') else {
            return Err(Error::format(path, "PLY header has no end_header line"));
        };
        line_no += 1;
        let raw = &rest[..nl];
        offset += nl + 1;
        let line = std::str::from_utf8(raw)
            .map_err(|_| Error::parse(path, line_no, "PLY header line is not text"))?
            .trim_end_matches('\r')
            .trim();
        if line_no == 1 {
            if line != "ply" {
                return Err(Error::format(
                    path,
                    "not a PLY file (first line is not `ply`)",
                ));
            }
            continue;
        }
        let fields: Vec<&str> = line.split_whitespace().collect();
        match fields.as_slice() {
            [] => {}
            ["comment", ..] | ["obj_info", ..] => {}
            ["format", f, "1.0"] => {
                encoding = Some(match *f {
                    "ascii" => PlyEncoding::Ascii,
                    "binary_little_endian" => PlyEncoding::BinaryLittleEndian,
                    "binary_big_endian" => PlyEncoding::BinaryBigEndian,
                    other => {
                        return Err(Error::parse(
                            path,
                            line_no,
                            format!("unknown PLY format {other:?}"),
                        ))
                    }
                });
            }
            ["element", name, count] => {
                let count = count.parse::<usize>().map_err(|_| {
                    Error::parse(
                        path,
                        line_no,
                        format!("element count {count:?} is not a count"),
                    )
                })?;
                elements.push(ElementHeader {
                    name: (*name).to_string(),
                    count,
                    properties: Vec::new(),
                });
            }
            ["property", "list", count, item, name] => {
                let element = elements
                    .last_mut()
                    .ok_or_else(|| Error::parse(path, line_no, "property before any element"))?;
                let (Some(count), Some(item)) = (scalar_kind(count), scalar_kind(item)) else {
                    return Err(Error::parse(path, line_no, "unknown list property type"));
                };
                element
                    .properties
                    .push(((*name).to_string(), PropertyType::List { count, item }));
            }
            ["property", ty, name] => {
                let element = elements
                    .last_mut()
                    .ok_or_else(|| Error::parse(path, line_no, "property before any element"))?;
                let kind = scalar_kind(ty).ok_or_else(|| {
                    Error::parse(path, line_no, format!("unknown property type {ty:?}"))
                })?;
                element
                    .properties
                    .push(((*name).to_string(), PropertyType::Scalar(kind)));
            }
            [first, ..] if first.as_bytes() == END => break,
            _ => {
                return Err(Error::parse(
                    path,
                    line_no,
                    format!("unrecognised PLY header line {line:?}"),
                ))
            }
        }
    }
    let encoding = encoding.ok_or_else(|| Error::format(path, "PLY header has no format line"))?;
    Ok((encoding, elements, offset))
}

/// A cursor over the body that reads values in the file's encoding.
struct Body<'a> {
    bytes: &'a [u8],
    pos: usize,
    encoding: PlyEncoding,
    path: &'a Path,
    /// ASCII: tokens of the body.
    tokens: std::str::SplitAsciiWhitespace<'a>,
}

impl<'a> Body<'a> {
    fn new(bytes: &'a [u8], encoding: PlyEncoding, path: &'a Path) -> Result<Self> {
        let text = if encoding == PlyEncoding::Ascii {
            std::str::from_utf8(bytes)
                .map_err(|_| Error::format(path, "ASCII PLY body is not text"))?
        } else {
            ""
        };
        Ok(Self {
            bytes,
            pos: 0,
            encoding,
            path,
            tokens: text.split_ascii_whitespace(),
        })
    }

    fn truncated(&self) -> Error {
        Error::format(
            self.path,
            "PLY body ends before all declared elements were read (truncated file?)",
        )
    }

    fn take<const N: usize>(&mut self) -> Result<[u8; N]> {
        let end = self.pos + N;
        let slice = self
            .bytes
            .get(self.pos..end)
            .ok_or_else(|| self.truncated())?;
        self.pos = end;
        let mut out = [0u8; N];
        out.copy_from_slice(slice);
        if self.encoding == PlyEncoding::BinaryBigEndian {
            out.reverse();
        }
        Ok(out)
    }

    fn read(&mut self, kind: ScalarKind) -> Result<f64> {
        if self.encoding == PlyEncoding::Ascii {
            let token = self.tokens.next().ok_or_else(|| self.truncated())?;
            let value: f64 = token.parse().map_err(|_| {
                Error::format(self.path, format!("PLY value {token:?} is not a number"))
            })?;
            if !kind.holds(value) && !matches!(kind, ScalarKind::F32) {
                return Err(Error::format(
                    self.path,
                    format!("PLY value {token} does not fit a {}", kind_name(kind)),
                ));
            }
            return Ok(if kind == ScalarKind::F32 {
                f64::from(value as f32)
            } else {
                value
            });
        }
        Ok(match kind {
            ScalarKind::I8 => f64::from(i8::from_le_bytes(self.take::<1>()?)),
            ScalarKind::U8 => f64::from(u8::from_le_bytes(self.take::<1>()?)),
            ScalarKind::I16 => f64::from(i16::from_le_bytes(self.take::<2>()?)),
            ScalarKind::U16 => f64::from(u16::from_le_bytes(self.take::<2>()?)),
            ScalarKind::I32 => f64::from(i32::from_le_bytes(self.take::<4>()?)),
            ScalarKind::U32 => f64::from(u32::from_le_bytes(self.take::<4>()?)),
            ScalarKind::F32 => f64::from(f32::from_le_bytes(self.take::<4>()?)),
            ScalarKind::F64 => f64::from_le_bytes(self.take::<8>()?),
        })
    }

    fn skip_element(&mut self, element: &ElementHeader) -> Result<()> {
        for _ in 0..element.count {
            for (_, ty) in &element.properties {
                match *ty {
                    PropertyType::Scalar(kind) => {
                        self.read(kind)?;
                    }
                    PropertyType::List { count, item } => {
                        let n = self.read(count)?;
                        if !(n >= 0.0 && n.fract() == 0.0) {
                            return Err(Error::format(
                                self.path,
                                format!("PLY list length {n} is invalid"),
                            ));
                        }
                        for _ in 0..n as usize {
                            self.read(item)?;
                        }
                    }
                }
            }
        }
        Ok(())
    }
}

/// Parses PLY bytes; `path` names the source in errors.
pub fn parse_ply(bytes: &[u8], path: &Path) -> Result<PointCloud> {
    let (encoding, elements, body_offset) = parse_header(bytes, path)?;
    let vertex_index = elements
        .iter()
        .position(|e| e.name == "vertex")
        .ok_or_else(|| Error::format(path, "PLY file has no vertex element"))?;
    let vertex = &elements[vertex_index];

    // Column roles.
    let mut kinds = Vec::with_capacity(vertex.properties.len());
    for (name, ty) in &vertex.properties {
        match ty {
            PropertyType::Scalar(kind) => kinds.push((name.as_str(), *kind)),
            PropertyType::List { .. } => {
                return Err(Error::format(
                    path,
                    format!(
                    "vertex property {name:?} is a list; pvmap reads scalar vertex properties only"
                ),
                ))
            }
        }
    }
    let find = |n: &str| kinds.iter().position(|(name, _)| *name == n);
    let (Some(ix), Some(iy), Some(iz)) = (find("x"), find("y"), find("z")) else {
        return Err(Error::format(path, "PLY vertex element lacks x, y or z"));
    };
    let color_columns = match (find("red"), find("green"), find("blue")) {
        (Some(r), Some(g), Some(b)) => Some([r, g, b]),
        _ => None,
    };
    let extra_columns: Vec<usize> = (0..kinds.len())
        .filter(|&i| ![ix, iy, iz].contains(&i) && color_columns.is_none_or(|c| !c.contains(&i)))
        .collect();

    let body = &bytes[body_offset..];
    // A hostile count must not make us allocate more than the body could hold.
    let min_bytes_per_vertex = match encoding {
        PlyEncoding::Ascii => 2 * kinds.len(),
        _ => kinds.iter().map(|(_, k)| k.size_bytes()).sum(),
    };
    if vertex.count.saturating_mul(min_bytes_per_vertex.max(1)) > body.len() + 1 {
        return Err(Error::format(
            path,
            format!(
                "PLY header declares {} vertices but the body has only {} bytes (truncated file?)",
                vertex.count,
                body.len()
            ),
        ));
    }
    let mut reader = Body::new(body, encoding, path)?;
    for element in &elements[..vertex_index] {
        reader.skip_element(element)?;
    }

    let n = vertex.count;
    let mut positions = Vec::with_capacity(n);
    let mut colors = color_columns.map(|_| Vec::with_capacity(n));
    let mut properties: Vec<PointProperty> = extra_columns
        .iter()
        .map(|&i| PointProperty {
            name: kinds[i].0.to_string(),
            kind: kinds[i].1,
            values: Vec::with_capacity(n),
        })
        .collect();
    let mut row = vec![0.0f64; kinds.len()];
    for _ in 0..n {
        for (slot, (_, kind)) in row.iter_mut().zip(&kinds) {
            *slot = reader.read(*kind)?;
        }
        positions.push(Point3::new(row[ix] as f32, row[iy] as f32, row[iz] as f32));
        if let (Some(colors), Some(cc)) = (colors.as_mut(), color_columns) {
            let channel = |i: usize| {
                let v = row[cc[i]];
                if kinds[cc[i]].1 == ScalarKind::F32 || kinds[cc[i]].1 == ScalarKind::F64 {
                    (v * 255.0).round().clamp(0.0, 255.0) as u8
                } else {
                    v.clamp(0.0, 255.0) as u8
                }
            };
            colors.push([channel(0), channel(1), channel(2)]);
        }
        for (prop, &i) in properties.iter_mut().zip(&extra_columns) {
            prop.values.push(row[i]);
        }
    }
    Ok(PointCloud {
        positions,
        colors,
        properties,
    })
}

/// Reads a PLY file.
pub fn read_ply(path: impl AsRef<Path>) -> Result<PointCloud> {
    let path = path.as_ref();
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    parse_ply(&bytes, path)
}

/// Encodes a cloud as PLY bytes (ASCII or binary little-endian).
pub fn encode_ply(cloud: &PointCloud, encoding: PlyEncoding) -> Result<Vec<u8>> {
    encode_mesh_ply(cloud, &[], encoding)
}

/// Encodes a triangle mesh as PLY bytes: `cloud` is its vertices (with their colours and
/// properties), `triangles` index them (an `element face` of `list uchar int vertex_indices`,
/// as Open3D, MeshLab and Blender read it; none written when empty).
pub fn encode_mesh_ply(
    cloud: &PointCloud,
    triangles: &[[u32; 3]],
    encoding: PlyEncoding,
) -> Result<Vec<u8>> {
    cloud.validate()?;
    if let Some(bad) = triangles.iter().find(|t| {
        t.iter()
            .any(|&i| i as usize >= cloud.len() || i > i32::MAX as u32)
    }) {
        return Err(Error::InvalidArgument(format!(
            "triangle {bad:?} indexes past the {} vertices",
            cloud.len()
        )));
    }
    for p in &cloud.properties {
        if let Some(bad) = p.values.iter().find(|&&v| !p.kind.holds(v)) {
            return Err(Error::InvalidArgument(format!(
                "point property {:?} value {bad} does not fit its type {}",
                p.name,
                kind_name(p.kind)
            )));
        }
    }
    let format = match encoding {
        PlyEncoding::Ascii => "ascii",
        PlyEncoding::BinaryLittleEndian => "binary_little_endian",
        PlyEncoding::BinaryBigEndian => {
            return Err(Error::InvalidArgument(
                "pvmap writes ASCII or little-endian PLY only".into(),
            ))
        }
    };
    let mut header = format!(
        "ply\nformat {format} 1.0\ncomment written by pvmap\nelement vertex {}\n\
         property float x\nproperty float y\nproperty float z\n",
        cloud.len()
    );
    if cloud.colors.is_some() {
        header.push_str("property uchar red\nproperty uchar green\nproperty uchar blue\n");
    }
    for p in &cloud.properties {
        let _ = writeln!(header, "property {} {}", kind_name(p.kind), p.name);
    }
    if !triangles.is_empty() {
        let _ = writeln!(header, "element face {}", triangles.len());
        header.push_str("property list uchar int vertex_indices\n");
    }
    header.push_str("end_header\n");
    let mut out = header.into_bytes();

    match encoding {
        PlyEncoding::Ascii => {
            let mut line = String::new();
            for i in 0..cloud.len() {
                line.clear();
                let p = cloud.positions[i];
                let _ = write!(line, "{} {} {}", p.x, p.y, p.z);
                if let Some(colors) = &cloud.colors {
                    let [r, g, b] = colors[i];
                    let _ = write!(line, " {r} {g} {b}");
                }
                for prop in &cloud.properties {
                    let v = prop.values[i];
                    match prop.kind {
                        ScalarKind::F32 => {
                            let _ = write!(line, " {}", v as f32);
                        }
                        _ => {
                            let _ = write!(line, " {v}");
                        }
                    }
                }
                line.push('\n');
                out.extend_from_slice(line.as_bytes());
            }
        }
        _ => {
            let stride = 12
                + if cloud.colors.is_some() { 3 } else { 0 }
                + cloud
                    .properties
                    .iter()
                    .map(|p| p.kind.size_bytes())
                    .sum::<usize>();
            out.reserve(stride * cloud.len());
            for i in 0..cloud.len() {
                let p = cloud.positions[i];
                for c in [p.x, p.y, p.z] {
                    out.extend_from_slice(&c.to_le_bytes());
                }
                if let Some(colors) = &cloud.colors {
                    out.extend_from_slice(&colors[i]);
                }
                for prop in &cloud.properties {
                    let v = prop.values[i];
                    // Every value was checked to fit its kind above, so these casts are exact.
                    match prop.kind {
                        ScalarKind::I8 => out.extend_from_slice(&(v as i8).to_le_bytes()),
                        ScalarKind::U8 => out.extend_from_slice(&(v as u8).to_le_bytes()),
                        ScalarKind::I16 => out.extend_from_slice(&(v as i16).to_le_bytes()),
                        ScalarKind::U16 => out.extend_from_slice(&(v as u16).to_le_bytes()),
                        ScalarKind::I32 => out.extend_from_slice(&(v as i32).to_le_bytes()),
                        ScalarKind::U32 => out.extend_from_slice(&(v as u32).to_le_bytes()),
                        ScalarKind::F32 => out.extend_from_slice(&(v as f32).to_le_bytes()),
                        ScalarKind::F64 => out.extend_from_slice(&v.to_le_bytes()),
                    }
                }
            }
        }
    }
    match encoding {
        PlyEncoding::Ascii => {
            for [a, b, c] in triangles {
                out.extend_from_slice(format!("3 {a} {b} {c}\n").as_bytes());
            }
        }
        _ => {
            out.reserve(13 * triangles.len());
            for t in triangles {
                out.push(3);
                for &i in t {
                    // Checked above: every index fits an int.
                    out.extend_from_slice(&(i as i32).to_le_bytes());
                }
            }
        }
    }
    Ok(out)
}

/// Writes a triangle mesh as a PLY file atomically (see [`encode_mesh_ply`]).
pub fn write_mesh_ply(
    path: impl AsRef<Path>,
    cloud: &PointCloud,
    triangles: &[[u32; 3]],
    encoding: PlyEncoding,
) -> Result<()> {
    write_atomic(path.as_ref(), &encode_mesh_ply(cloud, triangles, encoding)?)
}

/// Writes a PLY file atomically.
pub fn write_ply(path: impl AsRef<Path>, cloud: &PointCloud, encoding: PlyEncoding) -> Result<()> {
    write_atomic(path.as_ref(), &encode_ply(cloud, encoding)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> PointCloud {
        PointCloud {
            positions: vec![
                Point3::new(0.1, -2.5, 3.0),
                Point3::new(1e-7, 4.0, f32::MAX),
            ],
            colors: Some(vec![[255, 0, 7], [1, 2, 3]]),
            properties: vec![
                PointProperty {
                    name: "label".into(),
                    kind: ScalarKind::U16,
                    values: vec![0.0, 36.0],
                },
                PointProperty {
                    name: "confidence".into(),
                    kind: ScalarKind::F32,
                    values: vec![f64::from(0.3f32), 1.0],
                },
            ],
        }
    }

    /// Write → read is exact in both encodings.
    #[test]
    fn round_trip_exact() {
        for encoding in [PlyEncoding::Ascii, PlyEncoding::BinaryLittleEndian] {
            let bytes = encode_ply(&sample(), encoding).unwrap();
            let back = parse_ply(&bytes, Path::new("t.ply")).unwrap();
            assert_eq!(back, sample(), "{encoding:?}");
        }
    }

    /// Faces before and after the vertices are skipped; big-endian bodies are read.
    #[test]
    fn skips_other_elements_and_reads_big_endian() {
        let mut bytes = b"ply\nformat binary_big_endian 1.0\nelement face 1\n\
            property list uchar int vertex_indices\nelement vertex 1\nproperty float x\n\
            property float y\nproperty float z\nend_header\n"
            .to_vec();
        bytes.push(3);
        for i in [0i32, 1, 2] {
            bytes.extend_from_slice(&i.to_be_bytes());
        }
        for c in [1.0f32, 2.0, 3.0] {
            bytes.extend_from_slice(&c.to_be_bytes());
        }
        let cloud = parse_ply(&bytes, Path::new("t.ply")).unwrap();
        assert_eq!(cloud.positions, vec![Point3::new(1.0, 2.0, 3.0)]);
    }

    /// Truncated bodies, absurd counts and bad headers are errors naming the file.
    #[test]
    fn malformed_files() {
        let bytes = encode_ply(&sample(), PlyEncoding::BinaryLittleEndian).unwrap();
        let e = parse_ply(&bytes[..bytes.len() - 3], Path::new("cut.ply")).unwrap_err();
        assert!(e.to_string().starts_with("cut.ply: "), "{e}");
        let absurd = b"ply\nformat binary_little_endian 1.0\nelement vertex 999999999999\n\
            property float x\nproperty float y\nproperty float z\nend_header\n";
        assert!(parse_ply(absurd, Path::new("a.ply")).is_err());
        assert!(parse_ply(b"plx\n", Path::new("b.ply")).is_err());
        assert!(parse_ply(b"ply\nformat ascii 1.0\n", Path::new("c.ply")).is_err());
        let ascii_bad = b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\n\
            property float y\nproperty float z\nend_header\n1 2 zz\n";
        assert!(parse_ply(ascii_bad, Path::new("d.ply")).is_err());
    }

    /// A mesh's faces follow its vertices and read back as faces are skipped; a triangle past
    /// the vertices is refused.
    #[test]
    fn mesh_faces_are_written_after_the_vertices() {
        let triangles = [[0u32, 1, 1], [1, 0, 0]];
        for encoding in [PlyEncoding::Ascii, PlyEncoding::BinaryLittleEndian] {
            let bytes = encode_mesh_ply(&sample(), &triangles, encoding).unwrap();
            let text = String::from_utf8_lossy(&bytes);
            assert!(
                text.contains("element face 2\nproperty list uchar int vertex_indices\nend_header")
            );
            assert_eq!(
                parse_ply(&bytes, Path::new("m.ply")).unwrap(),
                sample(),
                "{encoding:?}"
            );
            if encoding == PlyEncoding::Ascii {
                assert!(text.ends_with("3 0 1 1\n3 1 0 0\n"), "{text}");
            } else {
                let tail = &bytes[bytes.len() - 26..];
                assert_eq!(tail[0], 3);
                assert_eq!(&tail[1..5], &0i32.to_le_bytes());
                assert_eq!(&tail[13..18], &[3, 1, 0, 0, 0]);
            }
        }
        assert!(encode_mesh_ply(&sample(), &[[0, 1, 2]], PlyEncoding::Ascii).is_err());
    }

    /// A value that does not fit its declared type is refused on writing.
    #[test]
    fn out_of_range_property_is_refused() {
        let mut cloud = sample();
        cloud.properties[0].values[0] = 70000.0;
        assert!(encode_ply(&cloud, PlyEncoding::Ascii).is_err());
    }
}
