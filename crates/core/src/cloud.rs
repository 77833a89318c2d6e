//! Coloured point clouds with extra per-point properties, and depth back-projection.

use nalgebra::Point3;
use rayon::prelude::*;

use crate::camera::PinholeCamera;
use crate::error::{Error, Result};
use crate::image::{is_valid_depth, DepthImage, RgbImage};
use crate::se3::Se3;

/// The scalar type of a point property, as PLY names them.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ScalarKind {
    /// `char` / `int8`
    I8,
    /// `uchar` / `uint8`
    U8,
    /// `short` / `int16`
    I16,
    /// `ushort` / `uint16`
    U16,
    /// `int` / `int32`
    I32,
    /// `uint` / `uint32`
    U32,
    /// `float` / `float32`
    F32,
    /// `double` / `float64`
    F64,
}

impl ScalarKind {
    /// Size of one value in bytes.
    pub fn size_bytes(self) -> usize {
        match self {
            ScalarKind::I8 | ScalarKind::U8 => 1,
            ScalarKind::I16 | ScalarKind::U16 => 2,
            ScalarKind::I32 | ScalarKind::U32 | ScalarKind::F32 => 4,
            ScalarKind::F64 => 8,
        }
    }

    /// Whether `value` is representable exactly in this type.
    pub fn holds(self, value: f64) -> bool {
        let in_int_range = |lo: f64, hi: f64| value.fract() == 0.0 && value >= lo && value <= hi;
        match self {
            ScalarKind::I8 => in_int_range(-128.0, 127.0),
            ScalarKind::U8 => in_int_range(0.0, 255.0),
            ScalarKind::I16 => in_int_range(-32768.0, 32767.0),
            ScalarKind::U16 => in_int_range(0.0, 65535.0),
            ScalarKind::I32 => in_int_range(-2147483648.0, 2147483647.0),
            ScalarKind::U32 => in_int_range(0.0, 4294967295.0),
            ScalarKind::F32 => value.is_nan() || f64::from(value as f32) == value,
            ScalarKind::F64 => true,
        }
    }
}

/// A named per-point scalar column (a label, a confidence, a normal component, …).
///
/// Values are held as `f64`, which represents every value of every [`ScalarKind`] exactly;
/// `kind` is the type the column is stored as in files.
#[derive(Debug, Clone, PartialEq)]
pub struct PointProperty {
    /// Property name (`label`, `confidence`, …).
    pub name: String,
    /// Storage type in files.
    pub kind: ScalarKind,
    /// One value per point.
    pub values: Vec<f64>,
}

/// A point cloud: positions, optional colours and any number of extra scalar properties.
///
/// Every column has one entry per point; [`PointCloud::validate`] checks it.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PointCloud {
    /// Point positions, in whatever frame the producer documents.
    pub positions: Vec<Point3<f32>>,
    /// Per-point colours, if the cloud has them.
    pub colors: Option<Vec<[u8; 3]>>,
    /// Extra per-point properties.
    pub properties: Vec<PointProperty>,
}

impl PointCloud {
    /// Number of points.
    pub fn len(&self) -> usize {
        self.positions.len()
    }

    /// Whether the cloud has no points.
    pub fn is_empty(&self) -> bool {
        self.positions.is_empty()
    }

    /// The property called `name`, if any.
    pub fn property(&self, name: &str) -> Option<&PointProperty> {
        self.properties.iter().find(|p| p.name == name)
    }

    /// Checks that every column has one entry per point and property names are unique and
    /// not those of positions or colours.
    pub fn validate(&self) -> Result<()> {
        let n = self.positions.len();
        if let Some(colors) = &self.colors {
            if colors.len() != n {
                return Err(Error::InvalidArgument(format!(
                    "point cloud has {n} positions but {} colours",
                    colors.len()
                )));
            }
        }
        for (i, p) in self.properties.iter().enumerate() {
            if p.values.len() != n {
                return Err(Error::InvalidArgument(format!(
                    "point property {:?} has {} values for {n} points",
                    p.name,
                    p.values.len()
                )));
            }
            if ["x", "y", "z", "red", "green", "blue"].contains(&p.name.as_str())
                || self.properties[..i].iter().any(|q| q.name == p.name)
                || p.name.is_empty()
                || p.name.contains(char::is_whitespace)
            {
                return Err(Error::InvalidArgument(format!(
                    "point property name {:?} is empty, repeated, reserved or has whitespace",
                    p.name
                )));
            }
        }
        Ok(())
    }

    /// The cloud with every position mapped through `b_from_a` (points in frame a → frame b).
    pub fn transformed(&self, b_from_a: &Se3) -> PointCloud {
        let t = b_from_a.cast::<f32>();
        PointCloud {
            positions: self.positions.par_iter().map(|p| t * p).collect(),
            colors: self.colors.clone(),
            properties: self.properties.clone(),
        }
    }
}

/// Options of [`back_project`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BackProjectOptions {
    /// Depths beyond this many metres are dropped (`f32::INFINITY` keeps all).
    pub max_depth_m: f32,
    /// Depths below this many metres are dropped.
    pub min_depth_m: f32,
}

impl Default for BackProjectOptions {
    fn default() -> Self {
        Self {
            max_depth_m: f32::INFINITY,
            min_depth_m: 0.0,
        }
    }
}

/// Back-projects every valid depth pixel into a cloud of `point_in_camera` positions, in row-major
/// pixel order, coloured from `rgb` when given.
///
/// Runs in parallel over rows (rayon): valid pixels are counted per row, rows get disjoint
/// slices of one output buffer, and each row is filled independently.
pub fn back_project(
    depth_m: &DepthImage,
    rgb: Option<&RgbImage>,
    camera: &PinholeCamera,
    options: &BackProjectOptions,
) -> Result<PointCloud> {
    let (width, height) = depth_m.dimensions();
    if (camera.width, camera.height) != (width, height) {
        return Err(Error::InvalidArgument(format!(
            "depth is {width}x{height} but the camera is {}x{}",
            camera.width, camera.height
        )));
    }
    if let Some(rgb) = rgb {
        if rgb.dimensions() != (width, height) {
            return Err(Error::InvalidArgument(format!(
                "depth is {width}x{height} but colour is {}x{}",
                rgb.width(),
                rgb.height()
            )));
        }
    }
    let keep = |d: f32| is_valid_depth(d) && d >= options.min_depth_m && d <= options.max_depth_m;
    let (ray_x, ray_y) = camera.ray_tables();

    let w = width as usize;
    let depth = depth_m.as_slice();
    let counts: Vec<usize> = depth
        .par_chunks(w.max(1))
        .map(|row| row.iter().filter(|&&d| keep(d)).count())
        .collect();
    let total: usize = counts.iter().sum();

    let mut positions = vec![Point3::origin(); total];
    let mut colors = rgb.map(|_| vec![[0u8; 3]; total]);

    // Disjoint output slices, one per row.
    let mut position_rows = Vec::with_capacity(counts.len());
    let mut rest = positions.as_mut_slice();
    for &c in &counts {
        let (row, tail) = rest.split_at_mut(c);
        position_rows.push(row);
        rest = tail;
    }
    let mut color_rows: Vec<Option<&mut [[u8; 3]]>> = match colors.as_mut() {
        Some(colors) => {
            let mut rows = Vec::with_capacity(counts.len());
            let mut rest = colors.as_mut_slice();
            for &c in &counts {
                let (row, tail) = rest.split_at_mut(c);
                rows.push(Some(row));
                rest = tail;
            }
            rows
        }
        None => (0..counts.len()).map(|_| None).collect(),
    };

    position_rows
        .par_iter_mut()
        .zip(color_rows.par_iter_mut())
        .enumerate()
        .for_each(|(v, (out_pos, out_col))| {
            let row = &depth[v * w..(v + 1) * w];
            let ry = ray_y[v];
            let mut k = 0;
            for (u, &d) in row.iter().enumerate() {
                if keep(d) {
                    out_pos[k] = Point3::new(ray_x[u] * d, ry * d, d);
                    if let (Some(out), Some(rgb)) = (out_col.as_deref_mut(), rgb) {
                        out[k] = rgb.as_slice()[v * w + u];
                    }
                    k += 1;
                }
            }
        });

    Ok(PointCloud {
        positions,
        colors,
        properties: Vec::new(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Point2;

    /// Each valid pixel lands where the camera's own back_project puts it; invalid ones vanish.
    #[test]
    fn back_projection_matches_camera_model() {
        let camera = PinholeCamera::new(100.0, -90.0, 3.5, 2.0, 7, 5).unwrap();
        let mut data = Vec::new();
        for v in 0..5 {
            for u in 0..7 {
                data.push(if (u + v) % 3 == 0 {
                    0.0
                } else {
                    0.5 + 0.1 * (u * v) as f32
                });
            }
        }
        data[3] = f32::NAN;
        let depth = DepthImage::from_vec(7, 5, data.clone()).unwrap();
        let rgb = RgbImage::from_vec(7, 5, (0..35).map(|i| [i as u8, 0, 0]).collect()).unwrap();
        let cloud =
            back_project(&depth, Some(&rgb), &camera, &BackProjectOptions::default()).unwrap();
        let mut expected = Vec::new();
        for (i, &d) in data.iter().enumerate() {
            if is_valid_depth(d) {
                let (u, v) = ((i % 7) as f64, (i / 7) as f64);
                expected.push((
                    camera.back_project(&Point2::new(u, v), f64::from(d)),
                    i as u8,
                ));
            }
        }
        assert_eq!(cloud.len(), expected.len());
        let colors = cloud.colors.as_ref().unwrap();
        for (k, (p, c)) in expected.iter().enumerate() {
            assert!((cloud.positions[k].cast::<f64>() - p).norm() < 1e-5);
            assert_eq!(colors[k][0], *c);
        }
    }

    /// Depth limits drop points outside [min, max].
    #[test]
    fn depth_limits() {
        let camera = PinholeCamera::new(1.0, 1.0, 0.0, 0.0, 3, 1).unwrap();
        let depth = DepthImage::from_vec(3, 1, vec![0.2, 1.0, 5.0]).unwrap();
        let options = BackProjectOptions {
            min_depth_m: 0.5,
            max_depth_m: 3.0,
        };
        let cloud = back_project(&depth, None, &camera, &options).unwrap();
        assert_eq!(cloud.positions, vec![Point3::new(1.0, 0.0, 1.0)]);
        assert!(cloud.colors.is_none());
    }

    /// Size mismatches are errors, not panics.
    #[test]
    fn size_mismatch_is_an_error() {
        let camera = PinholeCamera::new(1.0, 1.0, 0.0, 0.0, 3, 1).unwrap();
        let depth = DepthImage::filled(2, 1, 1.0);
        assert!(back_project(&depth, None, &camera, &BackProjectOptions::default()).is_err());
        let depth = DepthImage::filled(3, 1, 1.0);
        let rgb = RgbImage::filled(2, 1, [0; 3]);
        assert!(back_project(&depth, Some(&rgb), &camera, &BackProjectOptions::default()).is_err());
    }
}
