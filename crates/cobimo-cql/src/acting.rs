//! A policy's deterministic action as plain data: what a learner's acting network computes,
//! without candle, for export (`cobimo policy export --onnx`) and for anyone who runs the
//! policy elsewhere. Every learner whose action is one network's output has one: CQL/SAC,
//! TD3+BC, IQL and BC all act as a = m ⊙ tanh(f((s − μ) / σ)), f an MLP; BCQ and BEAR
//! select among VAE proposals by their critic, which is not one network, and have none.

use cobimo_nn::{Activation, Mlp, Normalizer};

use crate::error::Result;

/// One dense layer, y = x·W + b, with W row-major `[inputs, outputs]`.
#[derive(Debug, Clone, PartialEq)]
pub struct DenseLayer {
    pub inputs: usize,
    pub outputs: usize,
    pub weight: Vec<f32>,
    pub bias: Vec<f32>,
}

/// a = `max_action` ⊙ tanh(f(s')), s' = (s − mean) / std where `state_norm` is set, f the
/// `layers` with `activation` after every layer but the last.
#[derive(Debug, Clone, PartialEq)]
pub struct ActingGraph {
    pub obs_dim: usize,
    pub act_dim: usize,
    pub state_norm: Option<Normalizer>,
    pub layers: Vec<DenseLayer>,
    pub activation: Activation,
    pub max_action: Vec<f32>,
}

impl ActingGraph {
    /// The graph of `mlp` whose first `act_dim` outputs are the pre-squash action (a
    /// Gaussian actor's means; the log-σ columns are left out).
    pub(crate) fn from_mlp(
        mlp: &Mlp,
        act_dim: usize,
        state_norm: Option<Normalizer>,
        max_action: &[f32],
    ) -> Result<ActingGraph> {
        let mut layers = Vec::with_capacity(mlp.layers.len());
        for (i, l) in mlp.layers.iter().enumerate() {
            let (inputs, outputs) = l.weight.as_tensor().dims2()?;
            let weight: Vec<f32> = l.weight.as_tensor().flatten_all()?.to_vec1()?;
            let bias: Vec<f32> = l.bias.as_tensor().flatten_all()?.to_vec1()?;
            let keep = if i + 1 == mlp.layers.len() {
                act_dim
            } else {
                outputs
            };
            layers.push(DenseLayer {
                inputs,
                outputs: keep,
                weight: weight
                    .chunks_exact(outputs)
                    .flat_map(|row| row[..keep].iter().copied())
                    .collect(),
                bias: bias[..keep].to_vec(),
            });
        }
        Ok(ActingGraph {
            obs_dim: layers.first().map_or(0, |l| l.inputs),
            act_dim,
            state_norm,
            layers,
            activation: mlp.activation,
            max_action: max_action.to_vec(),
        })
    }

    /// The actions for row-major observations `[N, obs_dim]`, in f32 on the host: the
    /// reference an exported graph is checked against.
    pub fn act(&self, obs: &[f32]) -> Vec<f32> {
        let mut x: Vec<f32> = match &self.state_norm {
            Some(n) => obs
                .chunks_exact(self.obs_dim)
                .flat_map(|row| {
                    row.iter()
                        .zip(&n.mean)
                        .zip(&n.std)
                        .map(|((v, m), s)| (v - m) / s)
                })
                .collect(),
            None => obs.to_vec(),
        };
        for (i, l) in self.layers.iter().enumerate() {
            let hidden = i + 1 < self.layers.len();
            x = x
                .chunks_exact(l.inputs)
                .flat_map(|row| {
                    (0..l.outputs).map(move |o| {
                        let z = row.iter().enumerate().fold(l.bias[o], |acc, (k, v)| {
                            acc + v * l.weight[k * l.outputs + o]
                        });
                        match (hidden, self.activation) {
                            (false, _) => z,
                            (true, Activation::Relu) => z.max(0.0),
                            (true, Activation::Swish) => z / (1.0 + (-z).exp()),
                        }
                    })
                })
                .collect();
        }
        x.chunks_exact(self.act_dim)
            .flat_map(|row| row.iter().zip(&self.max_action).map(|(v, m)| m * v.tanh()))
            .collect()
    }
}
