//! Per-dimension standardisation of network inputs, fitted on training rows only and
//! saved with the model (MBPO's `StandardScaler`: std below 1e-12 becomes 1).

use candle_core::{Device, Tensor};
use serde::{Deserialize, Serialize};

use crate::error::Result;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct Normalizer {
    /// Per-dimension mean subtracted.
    pub mean: Vec<f32>,
    /// Per-dimension scale divided by.
    pub std: Vec<f32>,
}

impl Normalizer {
    /// Fits on the rows `rows` of a row-major `[N, dim]` array (f64 accumulation).
    pub fn fit(values: &[f32], dim: usize, rows: &[usize]) -> Normalizer {
        let n = rows.len().max(1) as f64;
        let mut mean = vec![0f64; dim];
        for &r in rows {
            for j in 0..dim {
                mean[j] += values[r * dim + j] as f64;
            }
        }
        mean.iter_mut().for_each(|m| *m /= n);
        let mut var = vec![0f64; dim];
        for &r in rows {
            for j in 0..dim {
                var[j] += (values[r * dim + j] as f64 - mean[j]).powi(2);
            }
        }
        let std = var
            .iter()
            .map(|v| {
                let s = (v / n).sqrt();
                if s < 1e-12 { 1.0 } else { s as f32 }
            })
            .collect();
        Normalizer {
            mean: mean.into_iter().map(|m| m as f32).collect(),
            std,
        }
    }

    pub fn identity(dim: usize) -> Normalizer {
        Normalizer {
            mean: vec![0.0; dim],
            std: vec![1.0; dim],
        }
    }

    pub fn dim(&self) -> usize {
        self.mean.len()
    }

    /// (x − mean) / std on the last dimension of `x`.
    pub fn apply(&self, x: &Tensor) -> Result<Tensor> {
        let d = self.dim();
        let dev = x.device();
        let mean = Tensor::from_slice(&self.mean, d, dev)?;
        let std = Tensor::from_slice(&self.std, d, dev)?;
        Ok(x.broadcast_sub(&mean)?.broadcast_div(&std)?)
    }

    /// Standardises a row-major host array into a `[rows, dim]` tensor.
    pub fn apply_host(&self, values: &[f32], device: &Device) -> Result<Tensor> {
        let d = self.dim();
        Ok(Tensor::from_vec(
            self.standardise(values),
            (values.len() / d, d),
            device,
        )?)
    }

    /// (x − mean) / std of each row of a row-major host array, on the host.
    pub fn standardise(&self, values: &[f32]) -> Vec<f32> {
        values
            .chunks_exact(self.dim())
            .flat_map(|row| {
                row.iter()
                    .zip(&self.mean)
                    .zip(&self.std)
                    .map(|((v, m), s)| (v - m) / s)
            })
            .collect()
    }
}
