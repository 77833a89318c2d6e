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
    write_ply, PinholeCamera, PlyEncoding, RgbdFrame, StampedPose, Trajectory, TumWriter,
};
use pvmap_semantics::LabelSet;
use rayon::prelude::*;

use crate::error::{Result, SimError};
use crate::gt_cloud::ground_truth_cloud;
use crate::noise::SensorModel;
use crate::presets::ScenePreset;
use crate::render::{render, RenderedFrame};
use crate::trajectory::{generate, MotionConfig, TrajectoryKind};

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
/// `pose` when configured.
pub fn render_with_sensor(
    config: &SynthConfig,
    scene: &crate::scene::Scene,
    previous: &Isometry3<f64>,
    pose: &Isometry3<f64>,
    index: usize,
) -> (RenderedFrame, RgbdFrame) {
    let mut rendered = render(scene, &config.camera, pose);
    let blur = config.sensor.motion_blur_samples.max(1);
    if blur > 1 {
        // Average colour over sub-poses between the previous and this pose.
        let mut sum: Vec<[f32; 3]> = rendered.linear_rgb.as_slice().to_vec();
        for k in 1..blur {
            let alpha = f64::from(k) / f64::from(blur);
            let sub = pvmap_core::se3::interpolate(pose, previous, alpha * 0.5);
            let extra = render(scene, &config.camera, &sub);
            for (s, e) in sum.iter_mut().zip(extra.linear_rgb.as_slice()) {
                for c in 0..3 {
                    s[c] += e[c];
                }
            }
        }
        let scale = 1.0 / blur as f32;
        for s in rendered.linear_rgb.as_mut_slice().iter_mut().zip(sum) {
            *s.0 = [s.1[0] * scale, s.1[1] * scale, s.1[2] * scale];
        }
    }
    let (rgb, depth_m) = config.sensor.apply(&rendered, config.seed, index as u64);
    let timestamp_s = config.start_time_s + index as f64 / config.frame_rate_hz;
    let frame = RgbdFrame {
        timestamp_s,
        rgb,
        depth_m,
    };
    (rendered, frame)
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
    let mut writer = TumWriter::create(out, config.camera, TUM_DEPTH_FACTOR)?;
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
                let previous = &poses[i.saturating_sub(1)];
                let (rendered, frame) = render_with_sensor(config, &scene, previous, &poses[i], i);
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
