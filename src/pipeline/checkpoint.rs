//! Checkpoints: [`Pipeline::checkpoint`] writes one, [`Pipeline::resume`] goes on from one (see
//! the module documentation of [`crate::pipeline`]).

use std::sync::mpsc;

use pvmap_core::PinholeCamera;
use pvmap_core::Trajectory;
use pvmap_map::SemanticVoxelMap;
use pvmap_semantics::Segmenter;
use serde::{Deserialize, Serialize};

use super::worker::Job;
use super::{
    KeyframeRecord, LabelTruth, Pipeline, PipelineConfig, PipelineError, PipelineStats, Result,
};

/// `checkpoint.json`: what a checkpoint folder holds (see the module documentation).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Checkpoint {
    /// Format version (1).
    pub version: u32,
    /// Frames pushed when it was written, over every resumed run; the last was tracked.
    pub frames_pushed: usize,
    /// The map file, in the checkpoint folder.
    pub map_file: String,
    /// The trajectory so far (TUM), in the checkpoint folder.
    pub trajectory_file: String,
    /// The keyframe poses so far (TUM, one line a keyframe, in id order), in the folder.
    pub keyframes_file: String,
    /// Map id of the next keyframe.
    pub next_keyframe_id: u64,
    /// Counters so far.
    pub stats: PipelineStats,
    /// The caller's own state, stored as given and never read by the pipeline (`pvmap map`'s
    /// runner keeps where it was in its sequence and what it skipped and lost; `None` for a
    /// checkpoint taken through [`Pipeline::checkpoint`] alone). Checkpoints of pvmap 0.1
    /// called it `extra`.
    #[serde(default, alias = "extra")]
    pub run: Option<serde_json::Value>,
}

/// What went wrong with a checkpoint ([`PipelineError::Checkpoint`] names its path).
#[derive(Debug, thiserror::Error)]
pub enum CheckpointFault {
    /// Reading, writing or listing the folder failed.
    #[error(transparent)]
    Io(#[from] std::io::Error),
    /// `checkpoint.json` is not valid.
    #[error(transparent)]
    Json(#[from] serde_json::Error),
    /// A trajectory file could not be read or written.
    #[error(transparent)]
    Trajectory(#[from] pvmap_core::Error),
    /// The worker could not save the map.
    #[error(transparent)]
    Map(#[from] pvmap_map::MapError),
    /// A version or content this pvmap does not resume.
    #[error(
        "version {version} with {frames_pushed} frames: not a checkpoint this pvmap can resume"
    )]
    Unsupported {
        /// The file's format version.
        version: u32,
        /// Frames it says were pushed.
        frames_pushed: usize,
    },
    /// The trajectory file holds no pose.
    #[error("the trajectory is empty")]
    EmptyTrajectory,
    /// The last frame pushed was not tracked.
    #[error("the last frame was not tracked; checkpoint after one that is")]
    NotTracked,
}

/// The name of a checkpoint's index file.
pub const CHECKPOINT_FILE: &str = "checkpoint.json";

/// What a resumed pipeline carries from before its checkpoint.
#[derive(Debug, Default)]
pub(super) struct Prefix {
    pub(super) trajectory: Vec<pvmap_core::StampedPose>,
    pub(super) keyframes: Vec<KeyframeRecord>,
    pub(super) stats: PipelineStats,
    /// Map id of this run's first observation.
    pub(super) observation_offset: u64,
    /// Sequence index of this run's frame 0.
    pub(super) frame_offset: usize,
}

impl Pipeline {
    /// Continues the run whose checkpoint is in `dir` (written by [`Pipeline::checkpoint`]).
    /// Returns the pipeline and the checkpoint. Push next the checkpoint's last frame (the
    /// last one pushed before it was written): the fresh tracker takes it again at its known
    /// pose, and it counts once.
    pub fn resume(
        camera: PinholeCamera,
        config: PipelineConfig,
        segmenter: Box<dyn Segmenter>,
        truth: Option<LabelTruth>,
        dir: &std::path::Path,
    ) -> Result<(Self, Checkpoint)> {
        let index = dir.join(CHECKPOINT_FILE);
        let bad = |fault: CheckpointFault| PipelineError::Checkpoint {
            path: index.clone(),
            source: fault,
        };
        let text = std::fs::read_to_string(&index).map_err(|e| bad(e.into()))?;
        let checkpoint: Checkpoint = serde_json::from_str(&text).map_err(|e| bad(e.into()))?;
        if checkpoint.version != 1 || checkpoint.frames_pushed == 0 {
            return Err(bad(CheckpointFault::Unsupported {
                version: checkpoint.version,
                frames_pushed: checkpoint.frames_pushed,
            }));
        }
        let map = SemanticVoxelMap::load(dir.join(&checkpoint.map_file))?;
        let trajectory = Trajectory::read_tum(dir.join(&checkpoint.trajectory_file))
            .map_err(|e| bad(e.into()))?;
        let keyframes = Trajectory::read_tum(dir.join(&checkpoint.keyframes_file))
            .map_err(|e| bad(e.into()))?;
        let Some(last) = trajectory.poses().last().copied() else {
            return Err(bad(CheckpointFault::EmptyTrajectory));
        };
        let mut pipeline = Self::build(camera, config, segmenter, truth, Some(map))?;
        pipeline.prefix = Prefix {
            // The last pose is tracked again as this run's first frame.
            trajectory: trajectory.poses()[..trajectory.len() - 1].to_vec(),
            keyframes: keyframes
                .poses()
                .iter()
                .enumerate()
                .map(|(id, p)| KeyframeRecord {
                    id,
                    timestamp_s: p.timestamp_s,
                    world_from_camera: p.world_from_camera,
                })
                .collect(),
            stats: checkpoint.stats,
            observation_offset: checkpoint.next_keyframe_id,
            frame_offset: checkpoint.frames_pushed - 1,
        };
        pipeline.set_initial_pose(last.world_from_camera);
        Ok((pipeline, checkpoint))
    }

    /// Writes a checkpoint into `dir` (created if needed): re-anchors the map to the current
    /// poses, waits for the worker to integrate every keyframe so far, saves the map, the
    /// trajectory and the keyframes, then `checkpoint.json`, then deletes the files of older
    /// checkpoints. Only after a tracked frame. Tracking waits for this (a full map save).
    pub fn checkpoint(
        &mut self,
        dir: &std::path::Path,
        run: Option<serde_json::Value>,
    ) -> Result<Checkpoint> {
        let bad = |fault: CheckpointFault| PipelineError::Checkpoint {
            path: dir.to_path_buf(),
            source: fault,
        };
        if !self.last_tracked {
            return Err(bad(CheckpointFault::NotTracked));
        }
        std::fs::create_dir_all(dir).map_err(|e| bad(e.into()))?;
        let frames_pushed = self.prefix.frame_offset + self.slam.stats().frames;
        let checkpoint = Checkpoint {
            version: 1,
            frames_pushed,
            map_file: format!("map-{frames_pushed}.pvmap"),
            trajectory_file: format!("trajectory-{frames_pushed}.tum"),
            keyframes_file: format!("keyframes-{frames_pushed}.tum"),
            next_keyframe_id: self.prefix.observation_offset + self.observations,
            stats: self.stats(),
            run,
        };
        self.queue_reanchor();
        self.feed(0)?;
        let (reply, answer) = mpsc::channel();
        let jobs = self.jobs.clone().ok_or(PipelineError::WorkerStopped)?;
        jobs.send(Job::Save(dir.join(&checkpoint.map_file), reply))
            .map_err(|_| self.worker_failure())?;
        match answer.recv() {
            Ok(Ok(())) => {}
            Ok(Err(e)) => return Err(bad(e.into())),
            Err(_) => return Err(self.worker_failure()),
        }
        self.trajectory_so_far()
            .write_tum(dir.join(&checkpoint.trajectory_file))
            .map_err(|e| bad(e.into()))?;
        let keyframes = Trajectory::new(
            self.keyframes_so_far()
                .iter()
                .map(|k| pvmap_core::StampedPose {
                    timestamp_s: k.timestamp_s,
                    world_from_camera: k.world_from_camera,
                })
                .collect(),
        )
        .map_err(|e| bad(e.into()))?;
        keyframes
            .write_tum(dir.join(&checkpoint.keyframes_file))
            .map_err(|e| bad(e.into()))?;
        let json = serde_json::to_string_pretty(&checkpoint).map_err(|e| bad(e.into()))?;
        pvmap_core::io::write_atomic(&dir.join(CHECKPOINT_FILE), json.as_bytes())
            .map_err(|e| bad(e.into()))?;
        // Older checkpoints' files are unreferenced now.
        let current = [
            checkpoint.map_file.as_str(),
            checkpoint.trajectory_file.as_str(),
            checkpoint.keyframes_file.as_str(),
        ];
        if let Ok(entries) = std::fs::read_dir(dir) {
            for entry in entries.flatten() {
                let name = entry.file_name().to_string_lossy().into_owned();
                let ours = ["map-", "trajectory-", "keyframes-"]
                    .iter()
                    .any(|p| name.starts_with(p));
                if ours && !current.contains(&name.as_str()) {
                    let _ = std::fs::remove_file(entry.path());
                }
            }
        }
        Ok(checkpoint)
    }
}
