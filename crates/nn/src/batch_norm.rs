//! Batch norm in eval mode as a per-channel affine map, and its fold into the layer before it
//! (the one place either engine folds a batch norm).
//!
//! `y = γ (x − μ) / √(σ² + ε) + β = s·x + t` with `s = γ/√(σ²+ε)`, `t = β − μ·s`, computed in
//! `f64`. Folded into a convolution whose output channel is the fastest index of its weight
//! matrix: `w' = w·s`, `b' = b·s + t`, each rounded to `f32` once.

use crate::NnError;

/// A batch norm's per-channel scale `s` and shift `t` (module doc).
#[derive(Debug, Clone, PartialEq)]
pub struct BatchNorm {
    /// `s = γ / √(σ² + ε)` per channel.
    pub scale: Vec<f64>,
    /// `t = β − μ·s` per channel.
    pub shift: Vec<f64>,
}

impl BatchNorm {
    /// From the stored parameters (each one value per channel).
    ///
    /// ```
    /// let bn = pvmap_nn::BatchNorm::new(&[2.0], &[1.0], &[3.0], &[3.0], 1.0).unwrap();
    /// assert_eq!((bn.scale[0], bn.shift[0]), (1.0, -2.0));
    /// ```
    pub fn new(
        gamma: &[f32],
        beta: &[f32],
        mean: &[f32],
        var: &[f32],
        epsilon: f64,
    ) -> Result<Self, NnError> {
        let c = gamma.len();
        if [beta.len(), mean.len(), var.len()] != [c; 3] {
            return Err(NnError::Shape(format!(
                "batch norm parameters of {c}, {}, {} and {} channels",
                beta.len(),
                mean.len(),
                var.len()
            )));
        }
        let scale: Vec<f64> = gamma
            .iter()
            .zip(var)
            .map(|(&g, &v)| f64::from(g) / (f64::from(v) + epsilon).sqrt())
            .collect();
        let shift = (0..c)
            .map(|k| f64::from(beta[k]) - f64::from(mean[k]) * scale[k])
            .collect();
        Ok(Self { scale, shift })
    }

    /// Channels.
    pub fn channels(&self) -> usize {
        self.scale.len()
    }

    /// Folds the norm into a layer before it: `weights` with the output channel as the fastest
    /// index (`weights.len()` a multiple of the channels), `bias` one per channel.
    pub fn fold(&self, weights: &mut [f32], bias: &mut [f32]) -> Result<(), NnError> {
        let c = self.channels();
        if c == 0 || bias.len() != c || !weights.len().is_multiple_of(c) {
            return Err(NnError::Shape(format!(
                "a batch norm of {c} channels after a layer of {} outputs and {} weights",
                bias.len(),
                weights.len()
            )));
        }
        self.scale_columns(weights);
        for (k, b) in bias.iter_mut().enumerate() {
            *b = (f64::from(*b) * self.scale[k] + self.shift[k]) as f32;
        }
        Ok(())
    }

    /// `w' = w·s` alone, for weights whose bias is folded elsewhere (output channel fastest).
    pub fn scale_columns(&self, weights: &mut [f32]) {
        let c = self.channels().max(1);
        for (i, v) in weights.iter_mut().enumerate() {
            *v = (f64::from(*v) * self.scale[i % c]) as f32;
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn the_fold_equals_the_norm_after_the_layer() {
        // Expect: for y = w·x + b over two outputs, bn(y) equals w'·x + b' to f32 rounding.
        let (gamma, beta, mean, var) = (
            [1.5f32, -0.5],
            [0.25f32, 2.0],
            [0.1f32, -3.0],
            [4.0f32, 0.25],
        );
        let bn = BatchNorm::new(&gamma, &beta, &mean, &var, 1e-5).unwrap();
        // Two inputs, two outputs, output fastest: w[i][o].
        let w = [0.3f32, -1.2, 2.0, 0.7];
        let b = [0.5f32, -0.25];
        let (mut wf, mut bf) = (w, b);
        bn.fold(&mut wf, &mut bf).unwrap();
        let x = [1.25f32, -0.75];
        for o in 0..2 {
            let y = f64::from(w[o]) * f64::from(x[0])
                + f64::from(w[2 + o]) * f64::from(x[1])
                + f64::from(b[o]);
            let norm = f64::from(gamma[o]) * (y - f64::from(mean[o]))
                / (f64::from(var[o]) + 1e-5).sqrt()
                + f64::from(beta[o]);
            let folded = wf[o] * x[0] + wf[2 + o] * x[1] + bf[o];
            assert!((f64::from(folded) - norm).abs() < 1e-5, "output {o}");
        }
        assert!(bn.fold(&mut [0.0; 3], &mut [0.0; 2]).is_err());
        assert!(BatchNorm::new(&gamma, &beta[..1], &mean, &var, 1e-5).is_err());
    }
}
