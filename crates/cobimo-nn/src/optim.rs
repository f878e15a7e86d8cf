//! Adam (Kingma & Ba) over a list of `Var`s, with inspectable moments so a learner can
//! checkpoint them. Weight decay is the loss's (MBPO adds per-layer L2 terms); a step
//! whose gradients come from host code can fold the L2 term's gradient in
//! ([`Adam::apply_host_grads`]).
//!
//! On the CPU the moments live in host buffers and each parameter takes one in-place pass
//! that reads θ, g, m, v once and writes θ, m, v (stock ops made about twelve passes with
//! fresh buffers). Its arithmetic is the stock composition's, operation for operation in
//! f32, so the two paths give the same bits (`tests/optim.rs`).

use candle_core::backprop::GradStore;
use candle_core::{CpuStorage, DType, InplaceOp1, Layout, Tensor, Var};
use rayon::prelude::*;

use crate::cpu::Ptr;
use crate::error::Result;
use crate::host_mlp::with_host_slices;
use crate::simd::{Level, multiversion};

/// A parameter's first and second moments.
#[derive(Debug)]
enum Moments {
    /// CPU f32 parameters: host buffers, updated in place.
    Host(Vec<f32>, Vec<f32>),
    /// Anywhere else: tensors, replaced each step.
    Tensors(Tensor, Tensor),
}

#[derive(Debug)]
pub struct Adam {
    vars: Vec<Var>,
    moments: Vec<Moments>,
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub step: u64,
}

fn host_eligible(t: &Tensor) -> bool {
    !crate::ops::unfused() && t.device().is_cpu() && t.dtype() == DType::F32
}

impl Adam {
    /// PyTorch's defaults: β = (0.9, 0.999), ε = 1e-8.
    pub fn new(vars: Vec<Var>, lr: f64) -> Result<Self> {
        let moments = vars
            .iter()
            .map(|v| {
                let t = v.as_tensor();
                Ok(if host_eligible(t) {
                    Moments::Host(vec![0.0; t.elem_count()], vec![0.0; t.elem_count()])
                } else {
                    Moments::Tensors(t.zeros_like()?, t.zeros_like()?)
                })
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Adam {
            vars,
            moments,
            lr,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            step: 0,
        })
    }

    /// The moments (first, second) of every parameter as tensors shaped like it, for
    /// checkpoints.
    pub fn moments(&self) -> Result<(Vec<Tensor>, Vec<Tensor>)> {
        let (mut ms, mut vs) = (Vec::new(), Vec::new());
        for (var, mom) in self.vars.iter().zip(&self.moments) {
            let t = var.as_tensor();
            match mom {
                Moments::Host(m, v) => {
                    ms.push(Tensor::from_slice(m, t.shape(), t.device())?);
                    vs.push(Tensor::from_slice(v, t.shape(), t.device())?);
                }
                Moments::Tensors(m, v) => {
                    ms.push(m.clone());
                    vs.push(v.clone());
                }
            }
        }
        Ok((ms, vs))
    }

    /// Restores moments and step count saved from an optimiser over the same parameters.
    pub fn set_moments(&mut self, m: Vec<Tensor>, v: Vec<Tensor>, step: u64) -> Result<()> {
        debug_assert_eq!(m.len(), self.vars.len());
        for ((slot, m), v) in self.moments.iter_mut().zip(m).zip(v) {
            *slot = match slot {
                Moments::Host(..) => Moments::Host(
                    m.flatten_all()?.to_vec1::<f32>()?,
                    v.flatten_all()?.to_vec1::<f32>()?,
                ),
                Moments::Tensors(..) => Moments::Tensors(m, v),
            };
        }
        self.step = step;
        Ok(())
    }

    /// One update from the gradients of `loss`.
    pub fn backward_step(&mut self, loss: &Tensor) -> Result<()> {
        let grads = loss.backward()?;
        self.apply(&grads)
    }

    pub fn apply(&mut self, grads: &GradStore) -> Result<()> {
        let grads: Vec<Option<Tensor>> = self
            .vars
            .iter()
            .map(|v| grads.get(v.as_tensor()).cloned())
            .collect();
        self.apply_grads(&grads)
    }

    /// Bias corrections 1/(1 − βᵗ) of the next step, counting it.
    fn next_step(&mut self) -> (f64, f64) {
        self.step += 1;
        (
            1.0 / (1.0 - self.beta1.powi(self.step as i32)),
            1.0 / (1.0 - self.beta2.powi(self.step as i32)),
        )
    }

    fn host_step(&self, c1: f64, c2: f64, decay: f32) -> HostStep {
        HostStep {
            beta1: self.beta1,
            beta2: self.beta2,
            c1,
            c2,
            eps: self.eps,
            lr: self.lr,
            decay,
        }
    }

    /// One update from gradients given in the order of the optimiser's parameters (`None`
    /// leaves a parameter as it is), for steps that compute gradients without autograd.
    pub fn apply_grads(&mut self, grads: &[Option<Tensor>]) -> Result<()> {
        debug_assert_eq!(grads.len(), self.vars.len());
        let (c1, c2) = self.next_step();
        for (i, g) in grads.iter().enumerate() {
            let Some(g) = g else {
                continue;
            };
            let step = self.host_step(c1, c2, 0.0);
            let (var, mom) = (&self.vars[i], &mut self.moments[i]);
            if let Moments::Host(m, v) = mom {
                let done =
                    with_host_slices(&[g], |g| step.run(var.as_tensor(), g[0], m, v).map(|_| ()));
                if let Some(r) = done {
                    r?;
                    continue;
                }
                // A gradient that is not host-readable: take the tensor path this once.
                let dev = var.as_tensor().device().clone();
                let shape = var.as_tensor().shape().clone();
                let (mt, vt) = (
                    Tensor::from_slice(m, &shape, &dev)?,
                    Tensor::from_slice(v, &shape, &dev)?,
                );
                let (mt, vt) = tensor_step(var, g, &mt, &vt, &step)?;
                *m = mt.flatten_all()?.to_vec1()?;
                *v = vt.flatten_all()?.to_vec1()?;
                continue;
            }
            if let Moments::Tensors(m, v) = mom {
                let (m2, v2) = tensor_step(var, g, m, v, &step)?;
                *mom = Moments::Tensors(m2, v2);
            }
        }
        Ok(())
    }

    /// One update from host gradients (one per parameter, in order), each first given
    /// the L2 term's gradient `decay[i]·θ` (what `decay[i]/2 · Σθ²` in the loss adds).
    /// Returns Σθ² of every parameter before the step (the L2 term's value over `decay`),
    /// computed in the same pass.
    pub fn apply_host_grads(&mut self, grads: Vec<Vec<f32>>, decay: &[f32]) -> Result<Vec<f64>> {
        debug_assert_eq!(grads.len(), self.vars.len());
        debug_assert_eq!(decay.len(), self.vars.len());
        let (c1, c2) = self.next_step();
        let mut squares = Vec::with_capacity(grads.len());
        for (i, g) in grads.into_iter().enumerate() {
            let step = self.host_step(c1, c2, decay[i]);
            let (var, mom) = (&self.vars[i], &mut self.moments[i]);
            match mom {
                Moments::Host(m, v) => squares.push(step.run(var.as_tensor(), &g, m, v)?),
                Moments::Tensors(m, v) => {
                    let p = var.as_tensor();
                    let sq = p
                        .sqr()?
                        .sum_all()?
                        .to_dtype(DType::F32)?
                        .to_scalar::<f32>()?;
                    squares.push(sq as f64);
                    let g = Tensor::from_vec(g, p.shape(), p.device())?;
                    let g = (g + (p * decay[i] as f64)?)?;
                    let (m2, v2) = tensor_step(var, &g, m, v, &step)?;
                    *mom = Moments::Tensors(m2, v2);
                }
            }
        }
        Ok(squares)
    }
}

/// The stock-op update; returns the new moments.
fn tensor_step(
    var: &Var,
    g: &Tensor,
    m: &Tensor,
    v: &Tensor,
    s: &HostStep,
) -> Result<(Tensor, Tensor)> {
    // Detached: a moment built from tracked tensors would keep the step's whole graph
    // alive, and each step's moments the previous step's: memory without end.
    let m = ((m * s.beta1)? + (g * (1.0 - s.beta1))?)?.detach();
    let v = ((v * s.beta2)? + (g.sqr()? * (1.0 - s.beta2))?)?.detach();
    let update = ((&m * s.c1)? / ((&v * s.c2)?.sqrt()? + s.eps)?)?;
    var.set(&(var.as_tensor() - (update * s.lr)?)?)?;
    Ok((m, v))
}

/// Values per parallel task of the in-place pass; fixed, so that the Σθ² partial sums
/// (added in order) are the same bytes whatever the thread count.
const CHUNK: usize = 1 << 14;

/// One Adam update of a CPU parameter in place, with host moments.
#[derive(Clone, Copy)]
struct HostStep {
    beta1: f64,
    beta2: f64,
    c1: f64,
    c2: f64,
    eps: f64,
    lr: f64,
    decay: f32,
}

/// The pieces of one in-place pass: the gradient, the moments (raw: each task writes
/// its own chunk) and the Σθ² partial sums.
struct Pass<'a> {
    step: HostStep,
    g: &'a [f32],
    m: Ptr,
    v: Ptr,
    squares: std::sync::Mutex<Vec<(usize, f64)>>,
}

impl HostStep {
    /// Runs the pass on `p` (CPU f32) with gradient `g` and moments `m`, `v`; returns Σθ²
    /// before the update.
    fn run(self, p: &Tensor, g: &[f32], m: &mut [f32], v: &mut [f32]) -> Result<f64> {
        let n = p.elem_count();
        if g.len() != n || m.len() != n || v.len() != n {
            return Err(candle_core::Error::Msg(format!(
                "adam: parameter of {n} values, gradient {}, moments {} and {}",
                g.len(),
                m.len(),
                v.len()
            ))
            .into());
        }
        let pass = Pass {
            step: self,
            g,
            m: Ptr(m.as_mut_ptr()),
            v: Ptr(v.as_mut_ptr()),
            squares: std::sync::Mutex::new(Vec::new()),
        };
        p.inplace_op1(&pass)?;
        let mut parts = pass.squares.into_inner().expect("no task panicked");
        parts.sort_by_key(|&(i, _)| i);
        Ok(parts.into_iter().map(|(_, s)| s).sum())
    }
}

impl InplaceOp1 for Pass<'_> {
    fn name(&self) -> &'static str {
        "cobimo-adam"
    }

    fn cpu_fwd(&self, storage: &mut CpuStorage, layout: &Layout) -> candle_core::Result<()> {
        let Some((a, b)) = layout.contiguous_offsets() else {
            candle_core::bail!("adam: parameter not contiguous");
        };
        let CpuStorage::F32(data) = storage else {
            candle_core::bail!("adam: parameter not f32");
        };
        let p = &mut data[a..b];
        let s = self.step;
        // As candle computes the stock composition: each product with a scalar is an
        // affine x·a + 0 in f32, `+ ε` an affine x·1 + ε.
        let (b1, r1) = (s.beta1 as f32, (1.0 - s.beta1) as f32);
        let (b2, r2) = (s.beta2 as f32, (1.0 - s.beta2) as f32);
        let (c1, c2, eps, lr) = (s.c1 as f32, s.c2 as f32, s.eps as f32, s.lr as f32);
        let k = Consts {
            b1,
            r1,
            b2,
            r2,
            c1,
            c2,
            eps,
            lr,
            decay: s.decay,
        };
        let (decay, level) = (k.decay, Level::active());
        let chunk = |c: usize, p: &mut [f32], g: &[f32]| {
            let at = c * CHUNK;
            // SAFETY: chunk c of the moments, as long as p's chunk; no other task touches
            // it, and the moments outlive the pass.
            let (m, v) = unsafe {
                (
                    std::slice::from_raw_parts_mut(self.m.at(at), p.len()),
                    std::slice::from_raw_parts_mut(self.v.at(at), p.len()),
                )
            };
            let sq = if decay != 0.0 {
                adam_decayed(level, p, g, m, v, &k)
            } else {
                adam_plain(level, p, g, m, v, &k)
            };
            self.squares
                .lock()
                .expect("no task panicked")
                .push((c, sq as f64));
        };
        if p.len() <= CHUNK {
            // One chunk: on this thread (handing it to the pool costs more than it takes).
            chunk(0, p, self.g);
        } else {
            p.par_chunks_mut(CHUNK)
                .zip(self.g.par_chunks(CHUNK))
                .enumerate()
                .for_each(|(c, (p, g))| chunk(c, p, g));
        }
        Ok(())
    }
}

/// The update's constants in f32.
struct Consts {
    b1: f32,
    r1: f32,
    b2: f32,
    r2: f32,
    c1: f32,
    c2: f32,
    eps: f32,
    lr: f32,
    decay: f32,
}

/// One element's update; returns θ² before it.
#[inline(always)]
fn adam_one<const DECAY: bool>(p: &mut f32, g: f32, m: &mut f32, v: &mut f32, k: &Consts) -> f32 {
    let sq = *p * *p;
    let g = if DECAY { g + k.decay * *p } else { g };
    *m = (*m * k.b1 + 0.0) + (g * k.r1 + 0.0);
    *v = (*v * k.b2 + 0.0) + ((g * g) * k.r2 + 0.0);
    let update = (*m * k.c1 + 0.0) / ((*v * k.c2 + 0.0).sqrt() * 1.0 + k.eps);
    *p -= update * k.lr + 0.0;
    sq
}

multiversion! {
    /// [`adam_chunk`] with weight decay, at a vector level (no FMA contraction: the same
    /// bits on every level).
    fn adam_decayed(p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32], k: &Consts) -> f32 = adam_chunk::<true>;
}

multiversion! {
    /// [`adam_chunk`] without weight decay, at a vector level.
    fn adam_plain(p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32], k: &Consts) -> f32 = adam_chunk::<false>;
}

/// A chunk's updates, eight lanes at a time so that the loop (and its Σθ², kept per
/// lane) vectorises; returns Σθ².
#[inline(always)]
fn adam_chunk<const DECAY: bool>(
    p: &mut [f32],
    g: &[f32],
    m: &mut [f32],
    v: &mut [f32],
    k: &Consts,
) -> f32 {
    let mut lanes = [0f32; 8];
    let mut pc = p.chunks_exact_mut(8);
    let mut gc = g.chunks_exact(8);
    let mut mc = m.chunks_exact_mut(8);
    let mut vc = v.chunks_exact_mut(8);
    for (((p, g), m), v) in (&mut pc).zip(&mut gc).zip(&mut mc).zip(&mut vc) {
        for j in 0..8 {
            lanes[j] += adam_one::<DECAY>(&mut p[j], g[j], &mut m[j], &mut v[j], k);
        }
    }
    let mut tail = 0f32;
    for (((p, &g), m), v) in pc
        .into_remainder()
        .iter_mut()
        .zip(gc.remainder())
        .zip(mc.into_remainder())
        .zip(vc.into_remainder())
    {
        tail += adam_one::<DECAY>(p, g, m, v, k);
    }
    lanes.iter().sum::<f32>() + tail
}
