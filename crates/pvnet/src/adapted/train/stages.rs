//! The three stages' epochs ([`super::AdaptStage`]): the pixel correction on cached trunk
//! features, VoxelNet one cloud a step, the fusion stack on the branches' scores, and the
//! class-weighted NLL they share.

use burn::optim::GradientsParams;
use burn::tensor::activation::log_softmax;
use burn::tensor::{Int, Tensor, TensorData};

use super::*;

impl Adapter {
    /// Steps `loss` through the optimiser.
    pub(super) fn step(&mut self, net: AdaptedPvNet, loss: Tensor<1>, lr: f64) -> AdaptedPvNet {
        let grads = GradientsParams::from_grads(loss.backward(), &net);
        self.optimizer.step(lr, net, grads)
    }

    pub(super) fn take(&mut self) -> Result<AdaptedPvNet> {
        self.net
            .take()
            .ok_or_else(|| PvNetError::Config("the adapter lost its network".into()))
    }

    pub(super) fn weighted_nll(&self, scores: Tensor<2>, labels: Vec<i64>) -> Tensor<1> {
        let weights = |l: i64| {
            usize::try_from(l)
                .ok()
                .and_then(|l| self.class_weights.get(l).copied())
                .unwrap_or(0.0)
        };
        self.nll(scores, labels, weights)
    }

    /// The NLL of `labels`, each weighted by `weight(label)`, over the cells of non-zero weight.
    pub(super) fn nll(
        &self,
        scores: Tensor<2>,
        labels: Vec<i64>,
        weight: impl Fn(i64) -> f32,
    ) -> Tensor<1> {
        let [b, _] = scores.dims();
        let weights: Vec<f32> = labels.iter().map(|&l| weight(l)).collect();
        let count = weights.iter().filter(|&&w| w > 0.0).count().max(1);
        let labels = Tensor::<2, Int>::from_data(TensorData::new(labels, [b, 1]), &self.device);
        let weights = Tensor::<2>::from_data(TensorData::new(weights, [b, 1]), &self.device);
        let picked = log_softmax(scores, 1).gather(1, labels);
        (-(picked * weights)).sum() / count as f32
    }

    pub(super) fn pixel_epoch(
        &mut self,
        train: &[AdaptSample],
        lr: f64,
        on_step: &mut dyn FnMut(usize, usize),
    ) -> Result<f64> {
        // Every targeted cell once, shuffled (every cell with the distillation term).
        let distill = self.options.distill;
        let mut cells: Vec<(u32, u32)> = train
            .iter()
            .enumerate()
            .flat_map(|(s, sample)| {
                sample
                    .targets
                    .iter()
                    .enumerate()
                    .filter(move |(_, &t)| t != 0 || distill > 0.0)
                    .map(move |(i, _)| (s as u32, i as u32))
            })
            .collect();
        if !train.iter().any(|s| s.targets.iter().any(|&t| t != 0)) {
            return Err(PvNetError::Input("no sample has a targeted cell".into()));
        }
        for i in (1..cells.len()).rev() {
            cells.swap(i, self.rng.below(i + 1));
        }
        let (f, c) = (train[0].trunk.feature_channels, train[0].trunk.classes);
        let steps = cells.len().div_ceil(self.options.batch_cells);
        let mut total = 0.0;
        for (step, batch) in cells.chunks(self.options.batch_cells).enumerate() {
            let b = batch.len();
            let (mut features, mut remap, mut labels) = (
                Vec::with_capacity(b * f),
                Vec::with_capacity(b * c),
                Vec::with_capacity(b),
            );
            for &(s, i) in batch {
                let (t, i) = (&train[s as usize].trunk, i as usize);
                if t.feature_channels != f || t.classes != c {
                    return Err(PvNetError::Input(format!(
                        "{}: {} feature channels and {} classes, the first sample {f} and {c}",
                        train[s as usize].name, t.feature_channels, t.classes
                    )));
                }
                features.extend_from_slice(&t.features[i * f..(i + 1) * f]);
                remap.extend_from_slice(&t.remap_log[i * c..(i + 1) * c]);
                labels.push(i64::from(train[s as usize].targets[i]));
            }
            let features = Tensor::<2>::from_data(TensorData::new(features, [b, f]), &self.device);
            let remap = Tensor::<2>::from_data(TensorData::new(remap, [b, c]), &self.device);
            let net = self.take()?;
            let scores = net.pixel_scores(features, remap.clone());
            let mut loss = if self.options.pixel_class_weighted {
                self.weighted_nll(scores.clone(), labels)
            } else {
                self.nll(scores.clone(), labels, |l| f32::from(u8::from(l != 0)))
            };
            if distill > 0.0 {
                // −Σ_c p_teacher(c) ln p_pixel(c), the mean over the batch's cells.
                let teacher = burn::tensor::activation::softmax(remap, 1);
                let ce = -(teacher * log_softmax(scores, 1)).sum() / b as f32;
                loss = loss + ce * distill;
            }
            total += f64::from(loss.clone().into_scalar::<f32>());
            let net = self.step(net, loss, lr);
            self.net = Some(net);
            on_step(step + 1, steps);
        }
        Ok(total / steps as f64)
    }

    pub(super) fn voxel_epoch(
        &mut self,
        train: &[AdaptSample],
        lr: f64,
        on_step: &mut dyn FnMut(usize, usize),
    ) -> Result<f64> {
        let mut order: Vec<usize> = (0..train.len()).collect();
        for i in (1..order.len()).rev() {
            order.swap(i, self.rng.below(i + 1));
        }
        let (mut total, mut steps) = (0.0, 0usize);
        let mirror_channel = self.net.as_ref().and_then(|n| n.points.mirror_channel());
        let batches = order.len().div_ceil(VOXEL_BATCH);
        for (k, chunk) in order.chunks(VOXEL_BATCH).enumerate() {
            // Only the cells with a point: empty cells would enter batch norm's statistics as
            // points at the origin (their share differs from frame to frame); the engine leaves
            // them out of the max pool alike. With several frames a step, each cloud is padded
            // to the longest by repeating its own points (which leaves its max pool unchanged;
            // the repeats carry no loss).
            let mut clouds = Vec::with_capacity(chunk.len());
            for &s in chunk {
                let sample = &train[s];
                let n = sample.targets.len();
                if sample.cloud.points.len() != 6 * n || sample.cloud.valid.len() != n {
                    return Err(PvNetError::Input(format!(
                        "{}: {} point values and {} flags for {n} targets",
                        sample.name,
                        sample.cloud.points.len(),
                        sample.cloud.valid.len()
                    )));
                }
                let kept: Vec<usize> = (0..n).filter(|&i| sample.cloud.valid[i] > 0.0).collect();
                let mirror = self.rng.uniform() < 0.5;
                if kept.iter().any(|&i| sample.targets[i] != 0) {
                    clouds.push((sample, kept, mirror));
                }
            }
            let Some(m) = clouds.iter().map(|c| c.1.len()).max() else {
                on_step(k + 1, batches);
                continue;
            };
            let b = clouds.len();
            let mut compact = vec![0.0f32; b * 6 * m];
            let mut labels = vec![0i64; b * m];
            for (j, (sample, kept, mirror)) in clouds.iter().enumerate() {
                let n = sample.targets.len();
                for ch in 0..6 {
                    let row = &mut compact[(j * 6 + ch) * m..(j * 6 + ch + 1) * m];
                    for (slot, value) in row.iter_mut().enumerate() {
                        let v = sample.cloud.points[ch * n + kept[slot % kept.len()]];
                        *value = if *mirror && mirror_channel == Some(ch) {
                            -v
                        } else {
                            v
                        };
                    }
                }
                for (slot, &i) in kept.iter().enumerate() {
                    labels[j * m + slot] = i64::from(sample.targets[i]);
                }
            }
            let points = Tensor::<3>::from_data(TensorData::new(compact, [b, 6, m]), &self.device);
            let valid = Tensor::<3>::ones([b, 1, m], &self.device);
            let net = self.take()?;
            let scores = net.voxel.point_scores(points, valid);
            let [_, c, _] = scores.dims();
            // [b, c, m] → [b·m, c]
            let scores = scores.swap_dims(1, 2).reshape([b * m, c]);
            let loss = self.weighted_nll(scores, labels);
            total += f64::from(loss.clone().into_scalar::<f32>());
            steps += 1;
            let net = self.step(net, loss, lr);
            self.net = Some(net);
            on_step(k + 1, batches);
        }
        Ok(total / steps.max(1) as f64)
    }

    pub(super) fn fusion_epoch(
        &mut self,
        train: &[AdaptSample],
        lr: f64,
        on_step: &mut dyn FnMut(usize, usize),
    ) -> Result<f64> {
        // The branches are frozen: their scores once, by the engine.
        let engine = CpuAdapted::compile(&self.net()?)?;
        if self.fresh.is_some() && self.out_of_scene.is_none() {
            self.out_of_scene = Some(self.out_of_scene_scores(train, on_step)?);
        }
        let mut order: Vec<usize> = (0..train.len()).collect();
        for i in (1..order.len()).rev() {
            order.swap(i, self.rng.below(i + 1));
        }
        let (mut total, mut steps) = (0.0, 0usize);
        for (k, &s) in order.iter().enumerate() {
            let sample = &train[s];
            let n = sample.targets.len();
            if sample.targets.iter().all(|&t| t == 0) {
                on_step(k + 1, order.len());
                continue;
            }
            let [gh, gw] = sample.trunk.grid;
            let c = engine.classes();
            let p = engine.forward(&sample.trunk, &sample.cloud, Branch::Pixel)?;
            let v = match self.out_of_scene.as_ref().and_then(|o| o.get(s)) {
                Some(v) if !v.is_empty() => v.clone(),
                _ => engine.forward(&sample.trunk, &sample.cloud, Branch::Voxel)?,
            };
            let device = self.device.clone();
            let map =
                |x: Vec<f32>| Tensor::<4>::from_data(TensorData::new(x, [1, c, gh, gw]), &device);
            let net = self.take()?;
            let fused = net.fusion.forward(vec![map(p), map(v)]);
            let scores = fused.reshape([c, n]).swap_dims(0, 1);
            let labels = sample.targets.iter().map(|&t| i64::from(t)).collect();
            let loss = self.weighted_nll(scores, labels);
            total += f64::from(loss.clone().into_scalar::<f32>());
            steps += 1;
            let net = self.step(net, loss, lr);
            self.net = Some(net);
            on_step(k + 1, order.len());
        }
        Ok(total / steps.max(1) as f64)
    }

    /// Each sample's voxel scores from a VoxelNet trained on the other scenes (empty where
    /// there is no other scene).
    pub(super) fn out_of_scene_scores(
        &mut self,
        train: &[AdaptSample],
        on_step: &mut dyn FnMut(usize, usize),
    ) -> Result<Vec<Vec<f32>>> {
        let mut scores = vec![Vec::new(); train.len()];
        let mut scenes: Vec<usize> = train.iter().map(|s| s.scene).collect();
        scenes.sort_unstable();
        scenes.dedup();
        let Some(fresh) = self.fresh.clone() else {
            return Ok(scores);
        };
        if scenes.len() < 2 {
            return Ok(scores);
        }
        let voxel_epochs = self.options.epochs[AdaptStage::Voxel.index()];
        for &scene in &scenes {
            let others: Vec<AdaptSample> =
                train.iter().filter(|s| s.scene != scene).cloned().collect();
            let options = AdaptOptions {
                epochs: [0, voxel_epochs, 0],
                seed: self.options.seed ^ (scene as u64 + 1).wrapping_mul(0x9e37_79b9_7f4a_7c15),
                ..self.options.clone()
            };
            let mut sub = Adapter::new(fresh.clone(), options, self.class_weights.clone())?;
            while !sub.finished() {
                sub.epoch(&others, &[], on_step)?;
            }
            let engine = CpuAdapted::compile(&sub.net()?)?;
            for (i, sample) in train.iter().enumerate() {
                if sample.scene == scene {
                    scores[i] = engine.forward(&sample.trunk, &sample.cloud, Branch::Voxel)?;
                }
            }
        }
        Ok(scores)
    }
}
