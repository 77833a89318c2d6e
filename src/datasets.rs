//! The synthetic worlds as a [`LabelledRgbdDataset`]: frames of furnished rooms rendered on
//! demand through the Kinect-like sensor model, with their exact labels (SUN RGB-D's 37
//! classes). What `pvmap train` trains on by default.
//!
//! ```
//! use pvmap::datasets::SyntheticRooms;
//! use pvmap::pvnet::dataset::LabelledRgbdDataset;
//!
//! let rooms = SyntheticRooms::from_names("living-room,office", 3, 7)?;
//! assert_eq!(rooms.len(), 6);
//! let frame = rooms.load(4)?;
//! assert_eq!(frame.name, "office/1");
//! assert_eq!(frame.labels.dimensions(), (frame.frame.width(), frame.frame.height()));
//! # Ok::<(), pvmap::pvnet::PvNetError>(())
//! ```

use nalgebra::Isometry3;
use pvmap_pvnet::dataset::{LabelledFrame, LabelledRgbdDataset};
use pvmap_pvnet::{PvNetError, Result};
use pvmap_semantics::LabelSet;
use pvmap_sim::{
    generate_trajectory, interior_raycast, render_with_sensor, Scene, ScenePreset, SynthConfig,
    TrajectoryKind,
};

/// Frames of a loop through each room (900 poses, 30 s of handheld motion), picked evenly.
const LOOP_POSES: usize = 900;

struct Room {
    name: String,
    synth: SynthConfig,
    scene: Scene,
    poses: Vec<Isometry3<f64>>,
    picked: Vec<usize>,
}

/// Synthetic rooms rendered on demand (see the module documentation).
pub struct SyntheticRooms {
    rooms: Vec<Room>,
    labels: LabelSet,
}

impl std::fmt::Debug for SyntheticRooms {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SyntheticRooms")
            .field(
                "rooms",
                &self
                    .rooms
                    .iter()
                    .map(|r| r.name.as_str())
                    .collect::<Vec<_>>(),
            )
            .field("frames", &self.len())
            .finish()
    }
}

impl SyntheticRooms {
    /// `frames_per_room` frames of each preset (a comma-separated list of `living-room`,
    /// `bedroom`, `office`, `random`), built and rendered from `seed`.
    pub fn from_names(names: &str, frames_per_room: usize, seed: u64) -> Result<Self> {
        let mut presets = Vec::new();
        for name in names.split(',').map(str::trim).filter(|s| !s.is_empty()) {
            let preset = ScenePreset::from_name(name).ok_or_else(|| {
                PvNetError::Config(format!(
                    "room {name}: choose living-room, bedroom, office or random"
                ))
            })?;
            presets.push((name.to_string(), preset));
        }
        Ok(Self::new(&presets, frames_per_room, seed))
    }

    /// `frames_per_room` frames of each `(name, preset)`.
    pub fn new(rooms: &[(String, ScenePreset)], frames_per_room: usize, seed: u64) -> Self {
        let rooms = rooms
            .iter()
            .map(|(name, preset)| {
                let synth = SynthConfig {
                    scene: *preset,
                    seed,
                    ..SynthConfig::default()
                };
                let scene = preset.build(seed);
                let poses = generate_trajectory(
                    TrajectoryKind::Loop,
                    &scene.free_space(),
                    &scene.interior(),
                    LOOP_POSES,
                    synth.frame_rate_hz,
                    &synth.motion,
                    seed,
                    &interior_raycast(scene.interior()),
                );
                let step = (poses.len() / frames_per_room.max(1)).max(1);
                let picked = (0..poses.len())
                    .step_by(step)
                    .take(frames_per_room)
                    .collect();
                Room {
                    name: name.clone(),
                    synth,
                    scene,
                    poses,
                    picked,
                }
            })
            .collect();
        Self {
            rooms,
            labels: LabelSet::sun_rgbd_37(),
        }
    }
}

impl LabelledRgbdDataset for SyntheticRooms {
    fn name(&self) -> &str {
        "pvmap synthetic rooms"
    }

    fn label_set(&self) -> &LabelSet {
        &self.labels
    }

    fn len(&self) -> usize {
        self.rooms.iter().map(|r| r.picked.len()).sum()
    }

    fn load(&self, index: usize) -> Result<LabelledFrame> {
        let mut i = index;
        for room in &self.rooms {
            if let Some(&pose_index) = room.picked.get(i) {
                let previous = room.poses[pose_index.saturating_sub(1)];
                let (rendered, frame) = render_with_sensor(
                    &room.synth,
                    &room.scene,
                    &previous,
                    &room.poses[pose_index],
                    pose_index,
                );
                return Ok(LabelledFrame {
                    name: format!("{}/{i}", room.name),
                    frame,
                    camera: room.synth.camera,
                    labels: rendered.labels,
                });
            }
            i -= room.picked.len();
        }
        Err(PvNetError::Input(format!(
            "frame {index} of {} synthetic frames",
            self.len()
        )))
    }
}
