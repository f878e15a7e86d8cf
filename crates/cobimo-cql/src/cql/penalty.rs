//! The conservative terms as tensors: CQL(H)'s penalty and the Lagrange multiplier's loss
//! (what the autograd path differentiates, and what the host pass is checked against).

use candle_core::Tensor;

use crate::error::Result;

/// The Lagrange multiplier's loss (CQL's `alpha_prime_loss`, OfflineRL-Kit's
/// `cql_alpha_loss`): −½ α′ (g₁ + g₂), α′ = clamp(exp(log α′), 0, 1e6), where gᵢ is critic
/// i's weighted penalty minus the threshold, a constant. Its gradient in log α′ is
/// −½ α′ (g₁ + g₂): α′ grows while the penalties exceed the threshold.
pub fn lagrange_loss(log_cql_alpha: &Tensor, gaps: [f32; 2]) -> Result<Tensor> {
    let cql_alpha = log_cql_alpha.exp()?.clamp(0f32, 1e6f32)?;
    Ok((cql_alpha * (-0.5 * (gaps[0] + gaps[1]) as f64))?.sum_all()?)
}

/// What the CQL(H) penalty of one critic is computed from. Shapes: `q_data` `[B]`, the
/// rest `[B, N]`; `log_uniform` is the log density of the uniform proposal.
pub struct PenaltyInputs<'a> {
    pub q_data: &'a Tensor,
    pub q_rand: &'a Tensor,
    pub log_uniform: f64,
    pub q_next: &'a Tensor,
    pub logp_next: &'a Tensor,
    pub q_curr: &'a Tensor,
    pub logp_curr: &'a Tensor,
}

/// The CQL(H) penalty (CQL's importance-sampled estimate of log ∫ exp Q): per state,
/// log-sum-exp at temperature T over the 3N values
/// `[Q(s, a_rand) − log U, Q(s, a_next) − log π(a_next|s'), Q(s, a_curr) − log π(a_curr|s)]`,
/// averaged over states, minus the mean Q of the data actions.
pub fn cql_penalty(p: &PenaltyInputs, temperature: f64) -> Result<Tensor> {
    let cat = Tensor::cat(
        &[
            (p.q_rand - p.log_uniform)?,
            (p.q_next - p.logp_next)?,
            (p.q_curr - p.logp_curr)?,
        ],
        1,
    )?;
    let x = (cat / temperature)?;
    let m = x.max_keepdim(1)?;
    let lse = (x.broadcast_sub(&m)?.exp()?.sum_keepdim(1)?.log()? + m)?.squeeze(1)?;
    Ok(((lse * temperature)?.mean_all()? - p.q_data.mean_all()?)?)
}
