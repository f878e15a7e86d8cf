//! The hidden activations every network here uses, as tensor ops (the fused CPU kernels
//! are `ops`').

use candle_core::Tensor;

use crate::error::Result;

/// Hidden activations.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Activation {
    Relu,
    /// x·sigmoid(x), MBPO's choice for the dynamics ensembles.
    Swish,
}

impl Activation {
    pub fn apply(self, x: &Tensor) -> Result<Tensor> {
        Ok(match self {
            Activation::Relu => x.relu()?,
            Activation::Swish => x.silu()?,
        })
    }
}
