//! Writing a synthetic sequence: TUM layout plus labels and the ground-truth cloud.
//!
//! The output folder holds what `pvmap_core::Sequence::open` reads without options — `rgb/`,
//! `depth/` (16-bit, factor 5000), `rgb.txt`, `depth.txt`, `associations.txt`,
//! `groundtruth.txt`, `camera.toml` — and also `labels/` and `instances/` (16-bit PNG, same
//! names as the colour images), `labels.tsv` (the SUN RGB-D 37 label set) and `gt_cloud.ply`
//! (x y z, label colour, `label`, `instance`).

use std::path::{Path, PathBuf};

use nalgebra::Isometry3;
use pvmap_core::io::images::write_labels_png;
use pvmap_core::io::tum::TUM_DEPTH_FACTOR;
use pvmap_core::{
    write_ply, BrownConrady, Image, PinholeCamera, PlyEncoding, RgbdFrame, StampedPose, Trajectory,
    TumWriter,
};
use pvmap_semantics::LabelSet;
use rayon::prelude::*;

use crate::error::{Result, SimError};
use crate::gt_cloud::ground_truth_cloud;
use crate::noise::SensorModel;
use crate::presets::ScenePreset;
use crate::render::{render, render_rows, RenderedFrame};
use crate::trajectory::{generate, MotionConfig, TrajectoryKind};

/// Real sensor effects beyond the noise model, each off by default and switchable on its own,
/// so that the difficulties of real frames can be developed against with exact ground truth.
///
/// Timing convention: a frame's timestamp is the depth image's mid-exposure; the ground truth
/// is the depth camera's pose then. Colour is rendered separately when any colour effect is
/// on: at `timestamp + color_time_offset_s`, each row `v` of it at a further
/// `rolling_shutter_readout_s · (v / height − ½)`, from a colour camera at
/// `world_from_depth · depth_from_color`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CaptureEffects {
    /// Rolling shutter of the colour camera: the time from the first row to the last, seconds
    /// (a Kinect v1 colour camera: about 0.03; `None`: global shutter).
    pub rolling_shutter_readout_s: Option<f64>,
    /// Auto-exposure: the colour gain wanders smoothly between `1/(1+a)` and `1+a` (a sum of
    /// three slow sinusoids, 0.05–0.3 Hz); `None`: constant exposure.
    pub exposure_gain_amplitude: Option<f64>,
    /// Vignetting: colour falls to `1 − v` at the image corners (quadratic in the radius);
    /// `None`: none.
    pub vignetting: Option<f32>,
    /// Colour captured this long after the depth, seconds (0: in sync).
    pub color_time_offset_s: f64,
    /// The colour camera's pose in the depth camera (misregistration: the identity for a
    /// registered sensor).
    pub depth_from_color: Isometry3<f64>,
    /// Lens distortion of both images (registered, as a TUM Kinect's are); written to
    /// `camera.toml`, so that readers undistort.
    pub distortion: Option<BrownConrady>,
}

impl Default for CaptureEffects {
    fn default() -> Self {
        Self {
            rolling_shutter_readout_s: None,
            exposure_gain_amplitude: None,
            vignetting: None,
            color_time_offset_s: 0.0,
            depth_from_color: Isometry3::identity(),
            distortion: None,
        }
    }
}

impl CaptureEffects {
    /// What a hand-held Kinect v1 shows: a 30 ms rolling shutter, ±25 % auto-exposure,
    /// 30 % vignetting, colour 4 ms after depth, 4 mm and 0.3° of misregistration and TUM
    /// freiburg1's lens distortion.
    pub fn kinect() -> Self {
        Self {
            rolling_shutter_readout_s: Some(0.03),
            exposure_gain_amplitude: Some(0.25),
            vignetting: Some(0.3),
            color_time_offset_s: 0.004,
            depth_from_color: Isometry3::new(
                nalgebra::Vector3::new(0.004, 0.0, 0.0),
                nalgebra::Vector3::new(0.0, 0.3f64.to_radians(), 0.0),
            ),
            distortion: pvmap_core::CameraPreset::Freiburg1.distortion(),
        }
    }

    /// Whether colour needs a render of its own.
    fn separate_color(&self) -> bool {
        self.rolling_shutter_readout_s.is_some()
            || self.color_time_offset_s != 0.0
            || self.depth_from_color != Isometry3::identity()
    }

    /// The auto-exposure gain at time `t_s`.
    fn gain(&self, seed: u64, t_s: f64) -> f32 {
        let Some(a) = self.exposure_gain_amplitude else {
            return 1.0;
        };
        let mut rng = crate::rng::Rng::stream(seed, 0xE4_05E);
        let x: f64 = (0..3)
            .map(|_| {
                let f = rng.range(0.05, 0.3);
                let phase = rng.range(0.0, std::f64::consts::TAU);
                (std::f64::consts::TAU * f * t_s + phase).sin() / 3.0
            })
            .sum();
        // x in [−1, 1]: the gain in [1/(1+a), 1+a], symmetric in log.
        ((1.0 + a).ln() * x).exp() as f32
    }
}

/// The pose at time `t_s` on a path sampled at `frame_rate_hz` from time 0 (interpolated;
/// held at the ends).
fn pose_at(poses: &[Isometry3<f64>], frame_rate_hz: f64, t_s: f64) -> Isometry3<f64> {
    let x = (t_s * frame_rate_hz).clamp(0.0, (poses.len().max(1) - 1) as f64);
    let i = (x.floor() as usize).min(poses.len().saturating_sub(2));
    match (poses.get(i), poses.get(i + 1)) {
        (Some(a), Some(b)) => pvmap_core::se3::interpolate(a, b, x - i as f64),
        (Some(a), None) => *a,
        _ => Isometry3::identity(),
    }
}

/// Frames rendered concurrently before their files are listed.
const CHUNK_FRAMES: usize = 8;

/// Everything that defines a synthetic sequence; the same config gives the same bytes.
#[derive(Debug, Clone, PartialEq)]
pub struct SynthConfig {
    /// Which room.
    pub scene: ScenePreset,
    /// Number of frames.
    pub frames: usize,
    /// Seed of everything random (room layout for `Random`, textures, path, noise).
    pub seed: u64,
    /// The sensor model (`SensorModel::none()` for exact data).
    pub sensor: SensorModel,
    /// Which path.
    pub trajectory: TrajectoryKind,
    /// Motion limits and jitter.
    pub motion: MotionConfig,
    /// The camera (default: PrimeSense 640×480).
    pub camera: PinholeCamera,
    /// Frame rate, Hz (default 30).
    pub frame_rate_hz: f64,
    /// Timestamp of the first frame, seconds.
    pub start_time_s: f64,
    /// Ground-truth cloud spacing, metres (default 0.01; `None` writes no cloud).
    pub gt_cloud_spacing_m: Option<f32>,
    /// Rolling shutter, exposure, vignetting, timing, misregistration, lens distortion
    /// (default: none).
    pub capture: CaptureEffects,
}

impl Default for SynthConfig {
    fn default() -> Self {
        Self {
            scene: ScenePreset::LivingRoom,
            frames: 900,
            seed: 7,
            sensor: SensorModel::kinect(),
            trajectory: TrajectoryKind::Loop,
            motion: MotionConfig::default(),
            camera: pvmap_core::CameraPreset::PrimeSense.camera(),
            frame_rate_hz: 30.0,
            start_time_s: 1.0,
            gt_cloud_spacing_m: Some(0.01),
            capture: CaptureEffects::default(),
        }
    }
}

/// What [`synthesize`] wrote.
#[derive(Debug, Clone, PartialEq)]
pub struct SynthSummary {
    /// The sequence folder.
    pub root: PathBuf,
    /// Frames written.
    pub frames: usize,
    /// Points in `gt_cloud.ply` (0 if none was written).
    pub gt_points: usize,
    /// Objects in the scene.
    pub objects: usize,
}

/// One frame rendered with the sensor model, including motion blur between `previous` and
/// `pose` when configured (the capture effects need the whole path: [`render_on_path`]).
pub fn render_with_sensor(
    config: &SynthConfig,
    scene: &crate::scene::Scene,
    previous: &Isometry3<f64>,
    pose: &Isometry3<f64>,
    index: usize,
) -> (RenderedFrame, RgbdFrame) {
    let path = [*previous, *pose];
    let rate = config.frame_rate_hz;
    let (rendered, mut frame) = render_frame(config, scene, &path, 1.0 / rate, index);
    frame.timestamp_s = config.start_time_s + index as f64 / rate;
    (rendered, frame)
}

/// Frame `index` of the path `poses` (at the frame rate, from time 0) with the sensor model
/// and the capture effects.
pub fn render_on_path(
    config: &SynthConfig,
    scene: &crate::scene::Scene,
    poses: &[Isometry3<f64>],
    index: usize,
) -> (RenderedFrame, RgbdFrame) {
    render_frame(
        config,
        scene,
        poses,
        index as f64 / config.frame_rate_hz,
        index,
    )
}

/// Renders at time `t_s` of `path` (sampled at the frame rate from time 0).
fn render_frame(
    config: &SynthConfig,
    scene: &crate::scene::Scene,
    path: &[Isometry3<f64>],
    t_s: f64,
    index: usize,
) -> (RenderedFrame, RgbdFrame) {
    let rate = config.frame_rate_hz;
    let capture = &config.capture;
    let pose = pose_at(path, rate, t_s);
    let mut rendered = render(scene, &config.camera, &pose);
    // Colour at time `t` of the path: under the rolling shutter band by band, from the colour
    // camera.
    let color_at = |color_t: f64| -> Image<[f32; 3]> {
        match capture.rolling_shutter_readout_s {
            Some(readout) => {
                let (w, h) = (config.camera.width as usize, config.camera.height as usize);
                let mut out = render_rows(scene, &config.camera, &pose, 0..0).linear_rgb;
                let band = ROLLING_SHUTTER_BAND_ROWS;
                for start in (0..h).step_by(band) {
                    let end = (start + band).min(h);
                    let mid = (start + end) as f64 * 0.5 / h as f64 - 0.5;
                    let row_pose =
                        pose_at(path, rate, color_t + readout * mid) * capture.depth_from_color;
                    let part = render_rows(scene, &config.camera, &row_pose, start..end);
                    out.as_mut_slice()[start * w..end * w]
                        .copy_from_slice(&part.linear_rgb.as_slice()[start * w..end * w]);
                }
                out
            }
            None => {
                let color_pose = pose_at(path, rate, color_t) * capture.depth_from_color;
                render(scene, &config.camera, &color_pose).linear_rgb
            }
        }
    };
    let color_t = t_s + capture.color_time_offset_s;
    // Colour of its own where its timing or camera differs from depth's.
    let mut color = if capture.separate_color() {
        color_at(color_t)
    } else {
        rendered.linear_rgb.clone()
    };
    let blur = config.sensor.motion_blur_samples.max(1);
    if blur > 1 {
        // Average colour over sub-exposures up to half a frame back, each read out as the
        // frame is (rolling shutter included).
        let mut sum: Vec<[f32; 3]> = color.as_slice().to_vec();
        for k in 1..blur {
            let alpha = f64::from(k) / f64::from(blur);
            let extra = color_at(color_t - alpha * 0.5 / rate);
            for (s, e) in sum.iter_mut().zip(extra.as_slice()) {
                for c in 0..3 {
                    s[c] += e[c];
                }
            }
        }
        let scale = 1.0 / blur as f32;
        for s in color.as_mut_slice().iter_mut().zip(sum) {
            *s.0 = [s.1[0] * scale, s.1[1] * scale, s.1[2] * scale];
        }
    }
    // Exposure gain and vignetting, in linear light.
    let gain = capture.gain(config.seed, t_s);
    let (w, h) = (config.camera.width as usize, config.camera.height as usize);
    let (cx, cy) = ((w as f32 - 1.0) * 0.5, (h as f32 - 1.0) * 0.5);
    let corner2 = cx * cx + cy * cy;
    for (i, c) in color.as_mut_slice().iter_mut().enumerate() {
        let falloff = capture.vignetting.map_or(1.0, |v| {
            let (dx, dy) = ((i % w) as f32 - cx, (i / w) as f32 - cy);
            1.0 - v * (dx * dx + dy * dy) / corner2
        });
        let k = gain * falloff;
        *c = [c[0] * k, c[1] * k, c[2] * k];
    }
    rendered.linear_rgb = color;
    if let Some(d) = &capture.distortion {
        rendered = distort(&rendered, &config.camera, d);
    }
    let (rgb, depth_m) = config.sensor.apply(&rendered, config.seed, index as u64);
    let timestamp_s = config.start_time_s + t_s;
    let frame = RgbdFrame {
        timestamp_s,
        rgb,
        depth_m,
    };
    (rendered, frame)
}

/// Rows a rolling shutter renders from one pose (30 ms over 480 rows: 1 ms a band).
const ROLLING_SHUTTER_BAND_ROWS: usize = 16;

/// The frame a distorting lens records: each pixel shows the ideal image at its undistorted
/// position (colour bilinear; depth, labels and incidence from the nearest ideal pixel). Depth
/// is the ideal camera's z, which undistortion gives back exactly.
fn distort(ideal: &RenderedFrame, camera: &PinholeCamera, d: &BrownConrady) -> RenderedFrame {
    let (w, h) = (camera.width, camera.height);
    let sources: Vec<Option<(f32, f32)>> = (0..h)
        .flat_map(|v| (0..w).map(move |u| (u, v)))
        .map(|(u, v)| {
            d.undistort_pixel(camera, f64::from(u), f64::from(v))
                .map(|(x, y)| (x as f32, y as f32))
        })
        .collect();
    let inside =
        |x: f32, y: f32| x >= 0.0 && y >= 0.0 && x <= (w - 1) as f32 && y <= (h - 1) as f32;
    let nearest = |s: Option<(f32, f32)>| -> Option<usize> {
        let (x, y) = s?;
        let (x, y) = (x.round(), y.round());
        inside(x, y).then(|| y as usize * w as usize + x as usize)
    };
    let pick = |data: &[f32], s: Option<(f32, f32)>| nearest(s).map_or(0.0, |i| data[i]);
    let pick16 = |data: &[u16], s: Option<(f32, f32)>| nearest(s).map_or(0, |i| data[i]);
    let linear = ideal.linear_rgb.as_slice();
    let wu = w as usize;
    let color = |s: Option<(f32, f32)>| -> [f32; 3] {
        let Some((x, y)) = s.filter(|&(x, y)| inside(x, y)) else {
            return [0.0; 3];
        };
        let (x0, y0) = (
            (x.floor() as usize).min(wu - 2),
            (y.floor() as usize).min(h as usize - 2),
        );
        let (ax, ay) = (x - x0 as f32, y - y0 as f32);
        let at = |xx: usize, yy: usize| linear[yy * wu + xx];
        let mut c = [0.0; 3];
        for (k, out) in c.iter_mut().enumerate() {
            let top = at(x0, y0)[k] * (1.0 - ax) + at(x0 + 1, y0)[k] * ax;
            let bottom = at(x0, y0 + 1)[k] * (1.0 - ax) + at(x0 + 1, y0 + 1)[k] * ax;
            *out = top * (1.0 - ay) + bottom * ay;
        }
        c
    };
    let image =
        |data: Vec<f32>| Image::from_vec(w, h, data).unwrap_or_else(|_| Image::filled(w, h, 0.0));
    let image16 =
        |data: Vec<u16>| Image::from_vec(w, h, data).unwrap_or_else(|_| Image::filled(w, h, 0));
    RenderedFrame {
        depth_m: image(
            sources
                .iter()
                .map(|&s| pick(ideal.depth_m.as_slice(), s))
                .collect(),
        ),
        labels: image16(
            sources
                .iter()
                .map(|&s| pick16(ideal.labels.as_slice(), s))
                .collect(),
        ),
        instances: image16(
            sources
                .iter()
                .map(|&s| pick16(ideal.instances.as_slice(), s))
                .collect(),
        ),
        incidence_cos: image(
            sources
                .iter()
                .map(|&s| pick(ideal.incidence_cos.as_slice(), s))
                .collect(),
        ),
        linear_rgb: Image::from_vec(w, h, sources.iter().map(|&s| color(s)).collect())
            .unwrap_or_else(|_| Image::filled(w, h, [0.0; 3])),
    }
}

/// Renders and writes the sequence into `out`, reporting `(done, total)` frames to `progress`.
pub fn synthesize(
    config: &SynthConfig,
    out: &Path,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<SynthSummary> {
    if config.frames == 0 {
        return Err(SimError::InvalidConfig("frames must be at least 1".into()));
    }
    if !(config.frame_rate_hz.is_finite() && config.frame_rate_hz > 0.0) {
        return Err(SimError::InvalidConfig(format!(
            "frame rate {} must be positive",
            config.frame_rate_hz
        )));
    }
    config.camera.validate()?;
    let scene = config.scene.build(config.seed);
    let raycast = |p: &nalgebra::Vector3<f64>, d: &nalgebra::Vector3<f64>| {
        scene
            .intersect(&crate::geometry::Ray::new(p.cast::<f32>(), d.cast::<f32>()))
            .map(|(_, hit)| f64::from(hit.t) * d.norm())
    };
    let poses = generate(
        config.trajectory,
        &scene.free_space(),
        &scene.interior(),
        config.frames,
        config.frame_rate_hz,
        &config.motion,
        config.seed,
        &raycast,
    );
    let mut writer = TumWriter::create(out, config.camera, TUM_DEPTH_FACTOR)?
        .with_distortion(config.capture.distortion);
    for sub in ["labels", "instances"] {
        let dir = out.join(sub);
        std::fs::create_dir_all(&dir).map_err(|e| pvmap_core::Error::io(&dir, e))?;
    }
    let mut done = 0;
    for chunk_start in (0..config.frames).step_by(CHUNK_FRAMES) {
        let chunk_end = (chunk_start + CHUNK_FRAMES).min(config.frames);
        let names: Vec<Result<(f64, String)>> = (chunk_start..chunk_end)
            .into_par_iter()
            .map(|i| {
                let (rendered, frame) = render_on_path(config, &scene, &poses, i);
                let name = writer.write_images(&frame)?;
                write_labels_png(out.join("labels").join(&name), &rendered.labels)?;
                write_labels_png(out.join("instances").join(&name), &rendered.instances)?;
                Ok((frame.timestamp_s, name))
            })
            .collect();
        for entry in names {
            let (t, name) = entry?;
            writer.record(t, &name)?;
            done += 1;
        }
        progress(done, config.frames);
    }
    let trajectory = Trajectory::new(
        poses
            .iter()
            .enumerate()
            .map(|(i, p)| StampedPose {
                timestamp_s: config.start_time_s + i as f64 / config.frame_rate_hz,
                world_from_camera: *p,
            })
            .collect(),
    )?;
    let root = writer.finish(Some(&trajectory))?;
    let labels = LabelSet::sun_rgbd_37();
    pvmap_core::io::write_atomic(&root.join("labels.tsv"), labels.to_tsv().as_bytes())?;
    let gt_points = match config.gt_cloud_spacing_m {
        Some(spacing) => {
            if !(spacing.is_finite() && spacing > 0.0) {
                return Err(SimError::InvalidConfig(format!(
                    "cloud spacing {spacing} must be positive"
                )));
            }
            let cloud = ground_truth_cloud(&scene, &labels, spacing);
            write_ply(
                root.join("gt_cloud.ply"),
                &cloud,
                PlyEncoding::BinaryLittleEndian,
            )?;
            cloud.len()
        }
        None => 0,
    };
    Ok(SynthSummary {
        root,
        frames: config.frames,
        gt_points,
        objects: scene.objects().len(),
    })
}
