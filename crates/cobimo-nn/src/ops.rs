//! Fused CPU ops for the layers every learner runs: stock candle
//! spends a third of a training step outside the matmuls — the bias gradient as a strided
//! scalar reduction, activations and their backward as many separate passes, fresh buffers
//! for each. [`affine`] computes `act(x)·W + b` (plain or batched over ensemble members) in
//! one op whose backward is three gemm-shaped passes and a contiguous column sum, and skips
//! gradients nothing asks for (the input of a first layer, the weights of a frozen net).
//!
//! On other devices, or for other dtypes, the same function composes stock candle ops, so
//! no code path assumes the CPU; `tests/ops.rs` checks that both give the same values and
//! gradients.

use candle_core::{CpuStorage, CustomOp1, CustomOp2, CustomOp3, DType, Layout, Shape, Tensor};
use rayon::prelude::*;

use crate::activation::Activation;
use crate::cpu::{Mat, gemm_into, uninit};
use crate::elementwise;
use crate::error::Result;
use crate::simd::Level;

/// `act(x)·w + b`, where `act` (if any) is the previous layer's activation applied to this
/// layer's input. Shapes: `x` `[N, in]`, `w` `[in, out]`, `b` `[out]` → `[N, out]`, or
/// batched over members `x` `[E, N, in]`, `w` `[E, in, out]`, `b` `[E, 1, out]` →
/// `[E, N, out]`.
pub fn affine(x: &Tensor, w: &Tensor, b: &Tensor, act: Option<Activation>) -> Result<Tensor> {
    let fused =
        !unfused() && x.device().is_cpu() && [x, w, b].iter().all(|t| t.dtype() == DType::F32);
    if !fused {
        return affine_reference(x, w, b, act);
    }
    let (x, w, b) = (x.contiguous()?, w.contiguous()?, b.contiguous()?);
    dims(x.dims(), w.dims(), b.dims()).map_err(candle_core::Error::msg)?;
    Ok(x.apply_op3(&w, &b, Affine { act })?)
}

/// Whether `COBIMO_UNFUSED` asks for stock candle ops everywhere (the path other devices
/// take, for tests on the CPU).
pub(crate) fn unfused() -> bool {
    // Read once: this runs for every layer of every step.
    static UNFUSED: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *UNFUSED.get_or_init(|| std::env::var_os("COBIMO_UNFUSED").is_some())
}

/// The stock-candle composition [`affine`] replaces (also its fallback off the CPU).
pub fn affine_reference(
    x: &Tensor,
    w: &Tensor,
    b: &Tensor,
    act: Option<Activation>,
) -> Result<Tensor> {
    let h = match act {
        Some(a) => a.apply(x)?,
        None => x.clone(),
    };
    Ok(h.matmul(w)?.broadcast_add(b)?)
}

/// (members, rows, in, out) from the three shapes, or why they do not fit.
fn dims(x: &[usize], w: &[usize], b: &[usize]) -> std::result::Result<Dims, String> {
    let bad = || format!("affine: x {x:?}, w {w:?}, b {b:?} do not fit");
    match (x, w, b) {
        (&[n, i], &[i2, o], &[o2]) if i == i2 && o == o2 => Ok(Dims { e: 1, n, i, o }),
        (&[e, n, i], &[e2, i2, o], &[e3, 1, o2]) if e == e2 && e == e3 && i == i2 && o == o2 => {
            Ok(Dims { e, n, i, o })
        }
        _ => Err(bad()),
    }
}

#[derive(Debug, Clone, Copy)]
struct Dims {
    e: usize,
    n: usize,
    i: usize,
    o: usize,
}

fn slice<'a>(s: &'a CpuStorage, l: &Layout) -> candle_core::Result<&'a [f32]> {
    let data = s.as_slice::<f32>()?;
    match l.contiguous_offsets() {
        Some((start, end)) => Ok(&data[start..end]),
        None => candle_core::bail!("fused op: operand not contiguous"),
    }
}

/// Element-wise work is split into blocks of this many values across the rayon pool.
const BLOCK: usize = 1 << 14;

fn activate(act: Option<Activation>, x: &[f32]) -> std::borrow::Cow<'_, [f32]> {
    let Some(act) = act else {
        return std::borrow::Cow::Borrowed(x);
    };
    let (mut h, level) = (uninit(x.len()), Level::active());
    h.par_chunks_mut(BLOCK)
        .zip(x.par_chunks(BLOCK))
        .for_each(|(h, x)| elementwise::activate(level, act, h, x));
    std::borrow::Cow::Owned(h)
}

/// g ⊙ act'(x), in place on `g`.
fn times_derivative(act: Activation, g: &mut [f32], x: &[f32]) {
    let level = Level::active();
    g.par_chunks_mut(BLOCK)
        .zip(x.par_chunks(BLOCK))
        .for_each(|(g, x)| elementwise::times_derivative(level, act, g, x));
}

/// dst[m×n] (row-major) = (accumulate ? dst : 0) + lhs[m×k]·rhs[k×n] for each member, as
/// tasks of (member, block of rows), each a single-threaded gemm: on two cores this beats
/// letting gemm split the work itself, for ensembles and for one big matrix alike (`cargo
/// xtask bench`).
#[allow(clippy::too_many_arguments)]
fn batched_gemm(
    dst: &mut [f32],
    members: usize,
    m: usize,
    n: usize,
    k: usize,
    lhs: (Mat, usize),
    rhs: (Mat, usize),
    accumulate: bool,
) {
    debug_assert_eq!(dst.len(), members * m * n);
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        // An empty product: nothing for gemm to write.
        if !accumulate {
            dst.fill(0.0);
        }
        return;
    }
    let threads = rayon::current_num_threads().max(1);
    let run = |chunk: &mut [f32], a: Mat, b: Mat, par: gemm::Parallelism| {
        // SAFETY: the pointers and strides describe live buffers of the checked sizes;
        // each call writes only its own chunk.
        unsafe {
            gemm_into(
                chunk.as_mut_ptr(),
                chunk.len() / n,
                n,
                k,
                a,
                b,
                accumulate,
                par,
            )
        }
    };
    // As many row blocks per member as threads, so that the tasks divide evenly whatever
    // the member count; none smaller than 32 rows, nor so small that gemm would take its
    // small-matrix kernel (at most 256 outputs), whose rounding differs: the split follows
    // the thread count, the bytes must not.
    let min_rows = (256 / n + 1).max(32);
    let mut blocks = threads.clamp(1, (m / min_rows).max(1));
    let mut rows_per = m.div_ceil(blocks);
    while blocks > 1 && m - (m.div_ceil(rows_per) - 1) * rows_per < min_rows {
        blocks -= 1;
        rows_per = m.div_ceil(blocks);
    }
    dst.par_chunks_mut(m * n)
        .enumerate()
        .flat_map(|(e, d)| {
            d.par_chunks_mut(rows_per * n)
                .enumerate()
                .map(move |(blk, c)| (e, blk, c))
        })
        .for_each(|(e, blk, chunk)| {
            let a = lhs.0.member(e, lhs.1).skip_rows(blk * rows_per);
            run(chunk, a, rhs.0.member(e, rhs.1), gemm::Parallelism::None)
        });
}

struct Affine {
    act: Option<Activation>,
}

impl CustomOp3 for Affine {
    fn name(&self) -> &'static str {
        "cobimo-affine"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let d = dims(l1.dims(), l2.dims(), l3.dims()).map_err(candle_core::Error::msg)?;
        let (x, w, b) = (slice(s1, l1)?, slice(s2, l2)?, slice(s3, l3)?);
        let h = activate(self.act, x);
        let Dims { e, n, i, o } = d;
        // The bias first; gemm accumulates the product onto it.
        let mut out = vec![0f32; e * n * o];
        out.par_chunks_mut(o * 64)
            .enumerate()
            .for_each(|(c, rows)| {
                for (r, row) in rows.chunks_exact_mut(o).enumerate() {
                    let m = (c * 64 + r) / n;
                    row.copy_from_slice(&b[m * o..(m + 1) * o]);
                }
            });
        let (hp, wp) = (h.as_ptr(), w.as_ptr());
        batched_gemm(
            &mut out,
            e,
            n,
            o,
            i,
            (Mat::new(hp, i, false), n * i),
            (Mat::new(wp, o, false), i * o),
            true,
        );
        let shape = if l1.dims().len() == 2 {
            Shape::from((n, o))
        } else {
            Shape::from((e, n, o))
        };
        Ok((CpuStorage::F32(out), shape))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let g = grad.contiguous()?;
        let dx = if x.track_op() {
            Some(g.apply_op3_no_bwd(w, x, &InputGrad { act: self.act })?)
        } else {
            None
        };
        let dw = if w.track_op() {
            Some(x.apply_op2_no_bwd(&g, &WeightGrad { act: self.act })?)
        } else {
            None
        };
        let db = if b.track_op() {
            Some(g.apply_op1_no_bwd(&ColumnSum)?.reshape(b.shape())?)
        } else {
            None
        };
        Ok((dx, dw, db))
    }
}

/// dx = (g·wᵀ) ⊙ act'(x) from (g, w, x).
struct InputGrad {
    act: Option<Activation>,
}

impl CustomOp3 for InputGrad {
    fn name(&self) -> &'static str {
        "cobimo-affine-input-grad"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (g, w, x) = (slice(s1, l1)?, slice(s2, l2)?, slice(s3, l3)?);
        let (e, i, o) = match l2.dims() {
            &[i, o] => (1, i, o),
            &[e, i, o] => (e, i, o),
            d => candle_core::bail!("affine grad: weight shape {d:?}"),
        };
        let n = g.len() / (e * o);
        let mut dx = uninit(e * n * i);
        let (gp, wp) = (g.as_ptr(), w.as_ptr());
        batched_gemm(
            &mut dx,
            e,
            n,
            i,
            o,
            (Mat::new(gp, o, false), n * o),
            (Mat::new(wp, o, true), i * o),
            false,
        );
        if let Some(act) = self.act {
            times_derivative(act, &mut dx, x);
        }
        Ok((CpuStorage::F32(dx), l3.shape().clone()))
    }
}

/// dw = act(x)ᵀ·g from (x, g).
struct WeightGrad {
    act: Option<Activation>,
}

impl CustomOp2 for WeightGrad {
    fn name(&self) -> &'static str {
        "cobimo-affine-weight-grad"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (x, g) = (slice(s1, l1)?, slice(s2, l2)?);
        let (e, n, i, o) = match (l1.dims(), l2.dims()) {
            (&[n, i], &[_, o]) => (1, n, i, o),
            (&[e, n, i], &[_, _, o]) => (e, n, i, o),
            (a, b) => candle_core::bail!("affine grad: shapes {a:?}, {b:?}"),
        };
        let h = activate(self.act, x);
        let mut dw = uninit(e * i * o);
        let (hp, gp) = (h.as_ptr(), g.as_ptr());
        batched_gemm(
            &mut dw,
            e,
            i,
            o,
            n,
            (Mat::new(hp, i, true), n * i),
            (Mat::new(gp, o, false), n * o),
            false,
        );
        let shape = if e == 1 && l1.dims().len() == 2 {
            Shape::from((i, o))
        } else {
            Shape::from((e, i, o))
        };
        Ok((CpuStorage::F32(dw), shape))
    }
}

/// Sums over the rows of `[N, out]` (or per member of `[E, N, out]`), reading each row
/// once, contiguously.
struct ColumnSum;

impl CustomOp1 for ColumnSum {
    fn name(&self) -> &'static str {
        "cobimo-column-sum"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let g = slice(s, l)?;
        let (e, n, o) = match l.dims() {
            &[n, o] => (1, n, o),
            &[e, n, o] => (e, n, o),
            d => candle_core::bail!("column sum: shape {d:?}"),
        };
        let mut out = vec![0f32; e * o];
        out.par_chunks_mut(o).enumerate().for_each(|(m, acc)| {
            for row in g[m * n * o..(m + 1) * n * o].chunks_exact(o) {
                acc.iter_mut().zip(row).for_each(|(a, v)| *a += v);
            }
        });
        Ok((CpuStorage::F32(out), Shape::from((e, o))))
    }
}
