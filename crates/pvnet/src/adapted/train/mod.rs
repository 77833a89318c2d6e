//! Training the adapted network from targets (e.g. a map's labels projected into keyframes,
//! `pvmap_map::targets`), in the paper's stages, each with the rest frozen:
//!
//! 1. [`AdaptStage::Pixel`]: the pixel branch's correction `W f + b`, on the targeted cells of
//!    every training sample in shuffled mini-batches (the trunk's features are cached: the trunk
//!    stays frozen).
//! 2. [`AdaptStage::Voxel`]: VoxelNet, one sample's cloud a step (its points with depth only),
//!    mirrored (x negated, where the point frame has an x: [`super::PointFrame::mirror_channel`]) with
//!    probability ½.
//! 3. [`AdaptStage::Fusion`]: the fusion stack on the two branches' scores (computed once by the
//!    CPU engine with the trained branches).
//!
//! Adam, with L2 weight decay; the loss is the paper's class-weighted NLL
//! ([`crate::train::class_weights`] of the targets' class counts). After every epoch
//! [`Adapter::save`] can write the network, the optimiser's state and the progress, and
//! [`Adapter::resume`] carries on from them, so an interrupted run ends where an uninterrupted
//! one would. Held-out samples give each epoch's agreement with their targets.

use std::path::{Path, PathBuf};
use std::time::Instant;

use burn::module::Module;
use burn::optim::decay::WeightDecayConfig;
use burn::optim::{AdamConfig, ModuleOptimizer};
use burn::tensor::Device;
use pvmap_core::rng::Rng;
use pvmap_core::LabelImage;
use serde::{Deserialize, Serialize};

use super::{AdaptedPvNet, TrunkOutput};
use crate::data::CpuGrid;
use crate::infer::CpuAdapted;
use crate::{Branch, PvNetError, Result};

mod stages;

/// One training stage.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum AdaptStage {
    /// The pixel branch's correction.
    Pixel,
    /// VoxelNet.
    Voxel,
    /// The fusion stack.
    Fusion,
}

impl AdaptStage {
    /// The stages in training order.
    pub const ALL: [AdaptStage; 3] = [Self::Pixel, Self::Voxel, Self::Fusion];

    /// The stage's name.
    pub fn name(&self) -> &'static str {
        match self {
            Self::Pixel => "pixel",
            Self::Voxel => "voxel",
            Self::Fusion => "fusion",
        }
    }

    /// The branch whose output the stage trains.
    pub fn branch(&self) -> Branch {
        match self {
            Self::Pixel => Branch::Pixel,
            Self::Voxel => Branch::Voxel,
            Self::Fusion => Branch::Fused,
        }
    }

    fn index(&self) -> usize {
        match self {
            Self::Pixel => 0,
            Self::Voxel => 1,
            Self::Fusion => 2,
        }
    }
}

/// One keyframe: the trunk's output, its cells' points and a target per cell (0 = none).
#[derive(Debug, Clone)]
pub struct AdaptSample {
    /// The trunk's output.
    pub trunk: TrunkOutput,
    /// The cells' points.
    pub cloud: CpuGrid,
    /// A class per cell, 0 where there is no target.
    pub targets: Vec<u16>,
    /// Where it came from (for reports).
    pub name: String,
    /// The scene (run) it belongs to: the fusion stage's out-of-scene VoxelNets leave one
    /// scene out at a time ([`Adapter::with_out_of_scene_fusion`]).
    pub scene: usize,
}

/// The target at each cell's frame pixel (`pixels` from [`super::trunk::cell_pixels`]).
pub fn cell_targets(targets: &LabelImage, pixels: &[(u32, u32)]) -> Result<Vec<u16>> {
    let (w, h) = targets.dimensions();
    pixels
        .iter()
        .map(|&(u, v)| {
            if u < w && v < h {
                Ok(targets.as_slice()[v as usize * w as usize + u as usize])
            } else {
                Err(PvNetError::Input(format!(
                    "cell pixel ({u}, {v}) outside a {w}x{h} target image"
                )))
            }
        })
        .collect()
}

/// Epochs, rates and batch of each stage.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AdaptOptions {
    /// Epochs of the pixel, voxel and fusion stages.
    pub epochs: [usize; 3],
    /// Adam's learning rate of each stage.
    pub learning_rate: [f64; 3],
    /// L2 weight decay.
    pub weight_decay: f32,
    /// Cells a pixel-stage step.
    pub batch_cells: usize,
    /// Seed of the sample order and mirrors.
    pub seed: u64,
    /// Weight of the pixel stage's distillation term: the cross-entropy from the trunk's own
    /// remapped probabilities to the pixel branch's, on every cell (targeted or not), so the
    /// correction moves the teacher only where the targets pay for it (0: none).
    #[serde(default)]
    pub distill: f32,
    /// Whether the pixel stage weighs its targets by class (the paper's weighting; the voxel and
    /// fusion stages always do).
    #[serde(default = "yes")]
    pub pixel_class_weighted: bool,
}

fn yes() -> bool {
    true
}

impl Default for AdaptOptions {
    /// The shipped model's settings.
    fn default() -> Self {
        Self {
            epochs: [8, 12, 6],
            learning_rate: [1e-3, 1e-3, 1e-4],
            weight_decay: 1e-4,
            batch_cells: 4096,
            seed: 7,
            distill: 1.0,
            pixel_class_weighted: true,
        }
    }
}

/// One finished epoch.
#[derive(Debug, Clone, PartialEq)]
pub struct AdaptEpoch {
    /// The stage.
    pub stage: AdaptStage,
    /// The epoch within the stage (0-based).
    pub epoch: usize,
    /// Mean training loss.
    pub mean_loss: f64,
    /// Share of the held-out samples' targeted cells the stage's branch gives the target's
    /// class (`None` without held-out samples).
    pub held_out_agreement: Option<f64>,
    /// Seconds the epoch took.
    pub seconds: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct AdaptState {
    stage: AdaptStage,
    epochs_done: usize,
    rng_state: u64,
}

const STATE_FILE: &str = "adapt-state.toml";
/// Frames a VoxelNet step (measured on the real kitchen and office: one frame a step of its
/// points with depth reached 58 % held-out agreement in 12 epochs; eight frames a step, padded,
/// took three times as long an epoch and had not after 4).
const VOXEL_BATCH: usize = 1;
const OPTIMIZER_FILE: &str = "adapt-optimizer.bpk";

/// The adapted network in training (module doc).
pub struct Adapter {
    net: Option<AdaptedPvNet>,
    optimizer: ModuleOptimizer,
    options: AdaptOptions,
    class_weights: Vec<f32>,
    stage: AdaptStage,
    epochs_done: usize,
    rng: Rng,
    device: Device,
    /// A freshly initialised network whose VoxelNet starts the out-of-scene VoxelNets.
    fresh: Option<AdaptedPvNet>,
    /// Each training sample's voxel scores from the VoxelNet that did not see its scene
    /// (computed when the fusion stage starts).
    out_of_scene: Option<Vec<Vec<f32>>>,
}

impl std::fmt::Debug for Adapter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Adapter")
            .field("stage", &self.stage)
            .field("epochs_done", &self.epochs_done)
            .finish_non_exhaustive()
    }
}

fn optimizer(options: &AdaptOptions) -> ModuleOptimizer {
    AdamConfig::new()
        .with_weight_decay(Some(WeightDecayConfig::new(options.weight_decay)))
        .init()
}

/// The targeted cells of each class over `samples` (index 0: cells without a target).
pub fn target_counts(samples: &[AdaptSample], classes: usize) -> Vec<u64> {
    let mut counts = vec![0u64; classes];
    for s in samples {
        for &t in &s.targets {
            if let Some(c) = counts.get_mut(usize::from(t)) {
                *c += 1;
            }
        }
    }
    counts
}

/// The class-weighted loss's weights from the targets' class counts (void = 0 gets none).
pub fn target_class_weights(samples: &[AdaptSample], classes: usize) -> Vec<f32> {
    let counts = target_counts(samples, classes);
    crate::loss::class_weights(&counts, Some(0), crate::loss::CLASS_WEIGHT_DELTA)
        .into_iter()
        .map(|w| w as f32)
        .collect()
}

impl Adapter {
    /// Starts training `net` (e.g. [`super::AdaptedConfig::init`]) at the first stage, on the
    /// autodiff CPU device.
    pub fn new(net: AdaptedPvNet, options: AdaptOptions, class_weights: Vec<f32>) -> Result<Self> {
        if options.batch_cells == 0 {
            return Err(PvNetError::Config("batch_cells must be at least 1".into()));
        }
        let device = Device::flex().autodiff();
        let stage = AdaptStage::ALL
            .into_iter()
            .find(|s| options.epochs[s.index()] > 0)
            .unwrap_or(AdaptStage::Fusion);
        Ok(Self {
            net: Some(net.fork(&device).train()),
            optimizer: optimizer(&options),
            rng: Rng::new(options.seed),
            options,
            class_weights,
            stage,
            epochs_done: 0,
            device,
            fresh: None,
            out_of_scene: None,
        })
    }

    /// Trains the fusion stack on out-of-scene voxel scores: when the fusion stage starts, one
    /// VoxelNet per training scene is trained (from `fresh`'s VoxelNet, the voxel stage's epochs)
    /// on the other scenes and scores that scene's samples, so that the stack learns how far to
    /// trust VoxelNet in a scene it has not seen, as it will be used. With one scene it changes
    /// nothing.
    pub fn with_out_of_scene_fusion(mut self, fresh: AdaptedPvNet) -> Self {
        self.fresh = Some(fresh);
        self
    }

    /// The stage in progress and its epochs done.
    pub fn progress(&self) -> (AdaptStage, usize) {
        (self.stage, self.epochs_done)
    }

    /// Whether every stage's epochs are done.
    pub fn finished(&self) -> bool {
        // A finished stage hands over to the next one with epochs, or stays finished.
        self.epochs_done >= self.options.epochs[self.stage.index()]
    }

    /// The network as trained so far, for inference on the CPU.
    pub fn net(&self) -> Result<AdaptedPvNet> {
        self.net
            .as_ref()
            .map(|n| n.valid().fork(&Device::flex()))
            .ok_or_else(|| PvNetError::Config("the adapter lost its network".into()))
    }

    /// Runs one epoch of the stage in progress over `train`, scoring `held_out`, and moves to
    /// the next stage when this one's epochs are done. `on_step(done, total)` follows the
    /// steps.
    pub fn epoch(
        &mut self,
        train: &[AdaptSample],
        held_out: &[AdaptSample],
        on_step: &mut dyn FnMut(usize, usize),
    ) -> Result<AdaptEpoch> {
        if self.finished() {
            return Err(PvNetError::Config("every stage is done".into()));
        }
        if train.is_empty() {
            return Err(PvNetError::Input(
                "training needs at least one sample".into(),
            ));
        }
        let start = Instant::now();
        let lr = self.options.learning_rate[self.stage.index()];
        let mean_loss = match self.stage {
            AdaptStage::Pixel => self.pixel_epoch(train, lr, on_step)?,
            AdaptStage::Voxel => self.voxel_epoch(train, lr, on_step)?,
            AdaptStage::Fusion => self.fusion_epoch(train, lr, on_step)?,
        };
        let stage = self.stage;
        let epoch = self.epochs_done;
        let engine = CpuAdapted::compile(&self.net()?)?;
        let held_out_agreement = agreement(&engine, held_out, stage.branch())?;
        self.epochs_done += 1;
        if self.epochs_done >= self.options.epochs[stage.index()] {
            if let Some(next) = AdaptStage::ALL
                .into_iter()
                .skip(stage.index() + 1)
                .find(|s| self.options.epochs[s.index()] > 0)
            {
                self.stage = next;
                self.epochs_done = 0;
                self.optimizer = optimizer(&self.options);
            }
        }
        Ok(AdaptEpoch {
            stage,
            epoch,
            mean_loss,
            held_out_agreement,
            seconds: start.elapsed().as_secs_f64(),
        })
    }

    /// Writes the optimiser's state and the progress into `dir` (the network is saved by the
    /// caller with [`super::weights::save`] from [`Adapter::net`]).
    pub fn save(&self, dir: &Path) -> Result<()> {
        let error = |path: PathBuf, message: String| PvNetError::Weights { path, message };
        std::fs::create_dir_all(dir).map_err(|e| error(dir.to_path_buf(), e.to_string()))?;
        let path = dir.join(OPTIMIZER_FILE);
        self.optimizer
            .save(&path)
            .map_err(|e| error(path.clone(), format!("writing the optimiser state: {e}")))?;
        let state = AdaptState {
            stage: self.stage,
            epochs_done: self.epochs_done,
            rng_state: self.rng.state(),
        };
        let path = dir.join(STATE_FILE);
        let text =
            toml::to_string_pretty(&state).map_err(|e| error(path.clone(), e.to_string()))?;
        pvmap_core::io::write_atomic(&path, text.as_bytes())
            .map_err(|e| error(path.clone(), e.to_string()))
    }

    /// Whether `dir` holds a saved state.
    pub fn has_saved_state(dir: &Path) -> bool {
        dir.join(STATE_FILE).is_file()
    }

    /// Carries on from [`Adapter::save`]'s `dir`, `net` being the network saved with it.
    pub fn resume(
        net: AdaptedPvNet,
        options: AdaptOptions,
        class_weights: Vec<f32>,
        dir: &Path,
    ) -> Result<Self> {
        let path = dir.join(STATE_FILE);
        let error = |message: String| PvNetError::Weights {
            path: path.clone(),
            message,
        };
        let text = std::fs::read_to_string(&path).map_err(|e| error(e.to_string()))?;
        let state: AdaptState = toml::from_str(&text).map_err(|e| error(e.to_string()))?;
        if state.epochs_done > options.epochs[state.stage.index()] {
            return Err(error(format!(
                "{} epochs of stage {} are done but the run has {}",
                state.epochs_done,
                state.stage.name(),
                options.epochs[state.stage.index()]
            )));
        }
        let mut adapter = Self::new(net, options, class_weights)?;
        adapter.stage = state.stage;
        adapter.epochs_done = state.epochs_done;
        adapter.rng = Rng::from_state(state.rng_state);
        if state.epochs_done > 0 {
            let path = dir.join(OPTIMIZER_FILE);
            let fresh = optimizer(&adapter.options);
            let current = std::mem::replace(&mut adapter.optimizer, fresh);
            // burn's loader `expect`s parameter ids: a corrupt file must be an error.
            let loaded =
                std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| current.load(&path)));
            adapter.optimizer = match loaded {
                Ok(Ok(o)) => o,
                Ok(Err(e)) => {
                    return Err(PvNetError::Weights {
                        path,
                        message: format!("reading the optimiser state: {e}"),
                    })
                }
                Err(_) => {
                    return Err(PvNetError::Weights {
                        path,
                        message: "the optimiser state is corrupt".into(),
                    })
                }
            };
        }
        Ok(adapter)
    }
}

/// The share of `samples`' targeted cells `branch` of `engine` labels as their target (`None`
/// without targeted cells).
pub fn agreement(
    engine: &CpuAdapted,
    samples: &[AdaptSample],
    branch: Branch,
) -> Result<Option<f64>> {
    let (mut agree, mut total) = (0usize, 0usize);
    for s in samples {
        let scores = engine.forward(&s.trunk, &s.cloud, branch)?;
        let n = s.targets.len();
        for (i, &t) in s.targets.iter().enumerate() {
            if t == 0 {
                continue;
            }
            let best = (0..engine.classes())
                .max_by(|&a, &b| scores[a * n + i].total_cmp(&scores[b * n + i]))
                .unwrap_or(0);
            total += 1;
            agree += usize::from(best == usize::from(t));
        }
    }
    Ok((total > 0).then(|| agree as f64 / total as f64))
}
