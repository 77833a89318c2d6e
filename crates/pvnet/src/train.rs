//! Training (paper, Sec. IV-A): three stages, SGD with momentum and weight decay, the step and
//! poly learning-rate policies, and a 10× learning rate for the fusion stacks when the whole
//! network is fine-tuned.
//!
//! - [`Stage::Pixel`]: the loss is PixelNet's alone, so only PixelNet's parameters get
//!   gradients (paper: step policy, 1e-3, ÷10 after 15 of 25 epochs).
//! - [`Stage::Voxel`]: VoxelNet's alone (paper: poly policy, power 0.9).
//! - [`Stage::Fusion`]: the whole network is fine-tuned through the fused output, the fusion
//!   stacks (newly initialised) at 10× the learning rate. The paper fine-tunes its three stacks
//!   one after another; here one stage fine-tunes all three together (their inputs come from
//!   networks already trained, so they do not compete).
//!
//! Each epoch visits the samples in an order drawn from the seed, mirrors each with
//! probability ½ (image, labels and cloud together), and reports the mean loss; [`evaluate`]
//! gives a validation confusion matrix.

use std::path::{Path, PathBuf};
use std::time::Instant;

use burn::module::Module;
use burn::optim::decay::WeightDecayConfig;
use burn::optim::momentum::MomentumConfig;
use burn::optim::{GradientsParams, ModuleOptimizer, SgdConfig};
use burn::tensor::{Device, Tensor, TensorData};
use pvmap_core::rng::Rng;
use pvmap_semantics::ConfusionMatrix;
use serde::{Deserialize, Serialize};

use crate::data::{batch, Prepared};
pub use crate::loss::{class_weights, weighted_nll, CLASS_WEIGHT_DELTA};
use crate::net::{Branch, PvNet};
use crate::{PvNetError, Result};

/// Which part of the network a stage trains.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stage {
    /// PixelNet.
    Pixel,
    /// VoxelNet.
    Voxel,
    /// The whole network through the fusion stacks.
    Fusion,
}

impl Stage {
    /// The branch whose output the stage's loss is computed on.
    pub fn branch(&self) -> Branch {
        match self {
            Self::Pixel => Branch::Pixel,
            Self::Voxel => Branch::Voxel,
            Self::Fusion => Branch::Fused,
        }
    }

    /// Parses [`Stage::name`].
    pub fn parse(name: &str) -> Option<Self> {
        match name {
            "pixel" => Some(Self::Pixel),
            "voxel" => Some(Self::Voxel),
            "fusion" => Some(Self::Fusion),
            _ => None,
        }
    }

    /// `pixel`, `voxel` or `fusion` (what `pvmap train --stage` reads).
    pub fn name(&self) -> &'static str {
        match self {
            Self::Pixel => "pixel",
            Self::Voxel => "voxel",
            Self::Fusion => "fusion",
        }
    }
}

/// How the learning rate changes over training.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum LrPolicy {
    /// Multiply by `factor` once `after_fraction` of the epochs are done (paper: 0.1 after
    /// 15 of 25 epochs).
    Step {
        /// Fraction of the epochs after which the rate drops.
        after_fraction: f64,
        /// The drop.
        factor: f64,
    },
    /// `base · (1 − t)^power` with `t` the fraction of training done (paper: power 0.9).
    Poly {
        /// The power.
        power: f64,
    },
}

impl LrPolicy {
    /// The rate at fraction `t ∈ [0, 1]` of training.
    pub fn rate(&self, base: f64, t: f64) -> f64 {
        let t = t.clamp(0.0, 1.0);
        match *self {
            Self::Step {
                after_fraction,
                factor,
            } => {
                if t >= after_fraction {
                    base * factor
                } else {
                    base
                }
            }
            Self::Poly { power } => base * (1.0 - t).powf(power),
        }
    }
}

/// Training settings.
#[derive(Debug, Clone, PartialEq)]
pub struct TrainConfig {
    /// The stage.
    pub stage: Stage,
    /// Epochs.
    pub epochs: usize,
    /// Samples per step (paper: 10).
    pub batch_size: usize,
    /// Base learning rate (paper: 1e-3).
    pub learning_rate: f64,
    /// Learning-rate policy.
    pub policy: LrPolicy,
    /// Momentum (paper: 0.9).
    pub momentum: f64,
    /// L2 weight decay (paper: 5e-4).
    pub weight_decay: f32,
    /// Multiplier of the fusion stacks' rate in [`Stage::Fusion`] (paper: 10).
    pub new_parameter_rate: f64,
    /// Mirror samples at random.
    pub flip: bool,
    /// Seed of the sample order and flips.
    pub seed: u64,
}

impl TrainConfig {
    /// The paper's settings for `stage` (step policy for PixelNet, poly for the others).
    pub fn paper(stage: Stage, epochs: usize) -> Self {
        Self {
            stage,
            epochs,
            batch_size: 10,
            learning_rate: 1e-3,
            policy: match stage {
                Stage::Pixel => LrPolicy::Step {
                    after_fraction: 15.0 / 25.0,
                    factor: 0.1,
                },
                _ => LrPolicy::Poly { power: 0.9 },
            },
            momentum: 0.9,
            weight_decay: 5e-4,
            new_parameter_rate: 10.0,
            flip: true,
            seed: 1,
        }
    }
}

/// What one epoch did.
#[derive(Debug, Clone, PartialEq)]
pub struct EpochReport {
    /// Epoch index (from 0).
    pub epoch: usize,
    /// Mean loss over its steps.
    pub mean_loss: f64,
    /// Learning rate used (base group).
    pub learning_rate: f64,
    /// Wall seconds.
    pub seconds: f64,
}

/// File of the optimiser state in a [`Trainer::save_state`] folder.
pub const OPTIMIZER_FILE: &str = "optimizer.bpk";
/// File of the trainer's own state in a [`Trainer::save_state`] folder.
pub const STATE_FILE: &str = "trainer.toml";

/// `trainer.toml`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct TrainerState {
    stage: String,
    epochs_done: usize,
    rng_state: u64,
}

/// Reads `dir/trainer.toml` and its stage.
fn read_state(dir: &Path) -> Result<(Stage, TrainerState)> {
    let path = dir.join(STATE_FILE);
    let state_error = |message: String| PvNetError::Weights {
        path: path.clone(),
        message,
    };
    let text = std::fs::read_to_string(&path)
        .map_err(|e| state_error(format!("reading the trainer state: {e}")))?;
    let state: TrainerState = toml::from_str(&text).map_err(|e| state_error(e.to_string()))?;
    let stage = Stage::parse(&state.stage)
        .ok_or_else(|| state_error(format!("unknown stage {:?}", state.stage)))?;
    Ok((stage, state))
}

/// One optimiser step, as [`Trainer::epoch_with`] reports it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepReport {
    /// Steps done in this epoch (from 1).
    pub step: usize,
    /// This batch's loss.
    pub loss: f64,
    /// Mean loss of the epoch so far.
    pub mean_loss: f64,
    /// Learning rate of the epoch.
    pub learning_rate: f64,
}

/// A network in training on an autodiff device.
pub struct Trainer {
    net: Option<PvNet>,
    optimizer: ModuleOptimizer,
    config: TrainConfig,
    weights: Tensor<1>,
    device: Device,
    epoch: usize,
    rng: Rng,
}

impl std::fmt::Debug for Trainer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Trainer")
            .field("config", &self.config)
            .field("epoch", &self.epoch)
            .finish_non_exhaustive()
    }
}

impl Trainer {
    /// Starts training `net` with loss weights `class_weights` (one a class) on `device`
    /// (an autodiff device, e.g. `Device::flex().autodiff()`).
    pub fn new(
        net: PvNet,
        config: TrainConfig,
        class_weights: &[f32],
        device: Device,
    ) -> Result<Self> {
        if config.batch_size == 0 || config.epochs == 0 {
            return Err(PvNetError::Config(
                "batch_size and epochs must be at least 1".into(),
            ));
        }
        let optimizer = SgdConfig::new()
            .with_momentum(Some(
                MomentumConfig::new()
                    .with_momentum(config.momentum)
                    .with_dampening(0.0),
            ))
            .with_weight_decay(Some(WeightDecayConfig::new(config.weight_decay)))
            .init();
        let weights = Tensor::<1>::from_data(
            TensorData::new(class_weights.to_vec(), [class_weights.len()]),
            &device,
        );
        Ok(Self {
            net: Some(net.fork(&device).train()),
            optimizer,
            rng: Rng::new(config.seed),
            config,
            weights,
            device,
            epoch: 0,
        })
    }

    /// Epochs done.
    pub fn epochs_done(&self) -> usize {
        self.epoch
    }

    /// Runs one epoch over `samples` (each must be labelled).
    pub fn epoch(&mut self, samples: &[Prepared]) -> Result<EpochReport> {
        self.epoch_with(samples, &mut |_| {})
    }

    /// Steps in an epoch over `samples`.
    pub fn steps_per_epoch(&self, samples: usize) -> usize {
        samples.div_ceil(self.config.batch_size)
    }

    /// [`Trainer::epoch`], calling `on_step` after every optimiser step (for progress bars).
    pub fn epoch_with(
        &mut self,
        samples: &[Prepared],
        on_step: &mut dyn FnMut(&StepReport),
    ) -> Result<EpochReport> {
        let start = Instant::now();
        if samples.is_empty() || samples.iter().any(|s| s.labels.is_none()) {
            return Err(PvNetError::Input(
                "training needs at least one sample, all labelled".into(),
            ));
        }
        let mut order: Vec<usize> = (0..samples.len()).collect();
        for i in (1..order.len()).rev() {
            order.swap(i, self.rng.below(i + 1));
        }
        let lr = self.config.policy.rate(
            self.config.learning_rate,
            self.epoch as f64 / self.config.epochs as f64,
        );
        let (mut total, mut steps) = (0.0, 0usize);
        for chunk in order.chunks(self.config.batch_size) {
            let flipped: Vec<Prepared> = chunk
                .iter()
                .map(|&i| {
                    if self.config.flip && self.rng.uniform() < 0.5 {
                        samples[i].flipped()
                    } else {
                        samples[i].clone()
                    }
                })
                .collect();
            let refs: Vec<&Prepared> = flipped.iter().collect();
            let (input, labels) = batch(&refs, &self.device)?;
            let Some((labels, mask)) = labels else {
                continue;
            };
            let Some(net) = self.net.take() else {
                return Err(PvNetError::Config("the trainer lost its network".into()));
            };
            let scores = net.forward(input, self.config.stage.branch());
            let loss = weighted_nll(scores, labels, mask, self.weights.clone());
            let step_loss = f64::from(loss.clone().into_scalar::<f32>());
            total += step_loss;
            steps += 1;
            let mut grads = loss.backward();
            let net = if self.config.stage == Stage::Fusion {
                let fusion = [
                    GradientsParams::from_module(&mut grads, &net.fuse16),
                    GradientsParams::from_module(&mut grads, &net.fuse8),
                    GradientsParams::from_module(&mut grads, &net.fuse4),
                ];
                let rest = GradientsParams::from_grads(grads, &net);
                let mut net = self.optimizer.step(lr, net, rest);
                for g in fusion {
                    net = self
                        .optimizer
                        .step(lr * self.config.new_parameter_rate, net, g);
                }
                net
            } else {
                let grads = GradientsParams::from_grads(grads, &net);
                self.optimizer.step(lr, net, grads)
            };
            self.net = Some(net);
            on_step(&StepReport {
                step: steps,
                loss: step_loss,
                mean_loss: total / steps as f64,
                learning_rate: lr,
            });
        }
        let report = EpochReport {
            epoch: self.epoch,
            mean_loss: total / steps.max(1) as f64,
            learning_rate: lr,
            seconds: start.elapsed().as_secs_f64(),
        };
        self.epoch += 1;
        Ok(report)
    }

    /// Saves what resuming needs besides the network (which the caller saves with
    /// [`crate::weights::save`] from [`Trainer::net`]): the optimiser's momentum buffers
    /// (`dir/optimizer.bpk`, keyed by parameter ids, which weight files keep) and
    /// `dir/trainer.toml` (the stage, epochs done, the sample-order generator).
    pub fn save_state(&self, dir: &Path) -> Result<()> {
        let io_error = |path: PathBuf, e: String| PvNetError::Weights { path, message: e };
        std::fs::create_dir_all(dir).map_err(|e| io_error(dir.to_path_buf(), e.to_string()))?;
        let optimizer = dir.join(OPTIMIZER_FILE);
        self.optimizer.save(&optimizer).map_err(|e| {
            io_error(
                optimizer.clone(),
                format!("writing the optimiser state: {e}"),
            )
        })?;
        let state = TrainerState {
            stage: self.config.stage.name().into(),
            epochs_done: self.epoch,
            rng_state: self.rng.state(),
        };
        let text = toml::to_string_pretty(&state)
            .map_err(|e| io_error(dir.join(STATE_FILE), e.to_string()))?;
        std::fs::write(dir.join(STATE_FILE), text)
            .map_err(|e| io_error(dir.join(STATE_FILE), e.to_string()))
    }

    /// The stage and epochs done of a [`Trainer::save_state`] folder.
    pub fn saved_progress(dir: &Path) -> Result<(Stage, usize)> {
        let (stage, state) = read_state(dir)?;
        Ok((stage, state.epochs_done))
    }

    /// Continues training saved by [`Trainer::save_state`]: `net` is the network saved with it
    /// (loaded with [`crate::weights::load`]), `config` the same stage's settings. The epoch
    /// count, learning-rate schedule position, momentum and sample order carry on where they
    /// stopped, so an interrupted run ends where an uninterrupted one would.
    pub fn resume(
        net: PvNet,
        config: TrainConfig,
        class_weights: &[f32],
        device: Device,
        dir: &Path,
    ) -> Result<Self> {
        let (stage, state) = read_state(dir)?;
        let state_error = |message: String| PvNetError::Weights {
            path: dir.join(STATE_FILE),
            message,
        };
        if stage != config.stage {
            return Err(state_error(format!(
                "the state is of stage {}, not {}",
                stage.name(),
                config.stage.name()
            )));
        }
        if state.epochs_done > config.epochs {
            return Err(state_error(format!(
                "{} epochs are done but the run has {}",
                state.epochs_done, config.epochs
            )));
        }
        let mut trainer = Self::new(net, config, class_weights, device)?;
        let optimizer_path = dir.join(OPTIMIZER_FILE);
        let optimizer = std::mem::replace(&mut trainer.optimizer, SgdConfig::new().init());
        // burn's loader `expect`s parameter ids on every record tensor: a corrupt or foreign
        // file must be an error, not a crash.
        let loaded = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            optimizer.load(&optimizer_path)
        }));
        trainer.optimizer = match loaded {
            Ok(Ok(o)) => o,
            Ok(Err(e)) => {
                return Err(PvNetError::Weights {
                    path: optimizer_path,
                    message: format!("reading the optimiser state: {e}"),
                })
            }
            Err(_) => {
                return Err(PvNetError::Weights {
                    path: optimizer_path,
                    message: "the optimiser state is corrupt (a tensor without a parameter id)"
                        .into(),
                })
            }
        };
        trainer.epoch = state.epochs_done;
        trainer.rng = Rng::from_state(state.rng_state);
        Ok(trainer)
    }

    /// The network as trained so far, for inference on `device`.
    pub fn net(&self, device: &Device) -> Option<PvNet> {
        self.net.as_ref().map(|n| n.valid().fork(device))
    }
}

/// Scores `samples` with `branch` and accumulates their confusion matrix (void ignored).
pub fn evaluate(
    net: &PvNet,
    samples: &[Prepared],
    branch: Branch,
    classes: usize,
    void: Option<u16>,
    device: &Device,
) -> Result<ConfusionMatrix> {
    let mut confusion = ConfusionMatrix::new(classes, void);
    for s in samples {
        let Some((labels, mask)) = &s.labels else {
            continue;
        };
        let (input, _) = batch(&[s], device)?;
        let predicted = net.forward(input, branch).argmax(1);
        let predicted: Vec<i64> = predicted.into_data().iter::<i64>().collect();
        for ((&gt, &m), &p) in labels.iter().zip(mask).zip(&predicted) {
            if m > 0.0 {
                confusion.add_pixel(gt as u16, p as u16)?;
            }
        }
    }
    Ok(confusion)
}
