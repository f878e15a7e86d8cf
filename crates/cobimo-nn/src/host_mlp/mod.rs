//! A whole MLP, forward and backward, on host buffers, for the training steps that
//! dominate a run (the dynamics ensembles, CQL's critics). Through candle's autograd a
//! step also pays, per op, a graph node, fresh buffers, a zero-filled gradient slot and a
//! barrier between threads; with 2 cores most of that runs on one of them while the other
//! waits. Here one call runs every layer of every member as
//! (member, block of rows) tasks, keeps what backward needs on a reusable [`Tape`] (each
//! layer's activation, written over its pre-activation, and σ for Swish), and returns the
//! parameter gradients.
//! What lies outside the network — the loss head, weight decay — the caller differentiates
//! by hand. `tests/host_mlp.rs` checks outputs and gradients against candle's autograd of
//! the same network.
//!
//! [`HostNet::train_pass`] and [`HostNet::train_pass_whole`] run a whole training step —
//! forward, the caller's loss head, backward — as one or two parallel sections with no
//! barrier between layers (what the ensembles and CQL's critics use); [`HostNet::forward`]
//! and [`HostNet::backward`] go layer by layer (the actor's loss, frozen critics).
//! `train_pass.rs` holds the block passes, `runtime.rs` where host passes run
//! ([`on_pool`], [`host_path`], [`with_host_slices`]).
//!
//! Every value is computed by one single-threaded gemm call or one sequential loop whose
//! order does not depend on how the rows were split, and no split leaves gemm a product
//! small enough for its differently rounding small-matrix kernel, so the results are the
//! same bytes whatever the thread count.

use std::sync::atomic::{AtomicUsize, Ordering::AcqRel};

use candle_core::{DType, Storage, Tensor};
use rayon::prelude::*;

use crate::activation::Activation;
use crate::cpu::{Mat, Ptr, gemm_into, uninit};
use crate::elementwise::{act_backward, bias_act_forward};

mod runtime;
mod train_pass;

pub use runtime::{host_path, on_pool, with_host_slices};
pub use train_pass::HeadBlock;

/// One layer's parameters per member: weight `[in, out]` and bias `[out]`, row-major.
pub struct HostLayer<'a> {
    pub weight: Vec<&'a [f32]>,
    pub bias: Vec<&'a [f32]>,
}

/// An MLP of `members` members with `sizes` `[in, hidden…, out]`, `act` after every layer
/// but the last.
pub struct HostNet<'a> {
    pub sizes: Vec<usize>,
    pub members: usize,
    pub act: Activation,
    pub layers: Vec<HostLayer<'a>>,
}

/// What a forward pass keeps for backward; reused from step to step.
#[derive(Debug, Default)]
pub struct Tape {
    rows: usize,
    /// The input, `[E, n, in]`, or `[n, in]` shared by every member.
    input: Vec<f32>,
    shared_input: bool,
    /// Per layer, `[E, n, out_l]`: act(z) for hidden layers, z for the last (the output).
    out: Vec<Vec<f32>>,
    /// Per hidden layer, σ(z) for Swish (empty for ReLU).
    sig: Vec<Vec<f32>>,
    /// Gradient buffers backward hands back, for the next step.
    spare: Vec<Vec<f32>>,
    /// Per layer, ∂loss/∂z `[E, n, out_l]` ([`HostNet::train_pass`] keeps them all).
    grad: Vec<Vec<f32>>,
}

impl Tape {
    /// The network's output `[E, n, out]` after [`HostNet::forward`].
    pub fn output(&self) -> &[f32] {
        self.out.last().map(Vec::as_slice).unwrap_or(&[])
    }

    pub fn rows(&self) -> usize {
        self.rows
    }

    /// A spare buffer of `len` values (contents unspecified), reusing one large enough.
    fn take_spare(&mut self, len: usize) -> Vec<f32> {
        match self.spare.iter().position(|v| v.capacity() >= len) {
            Some(i) => {
                let mut v = self.spare.swap_remove(i);
                v.clear();
                // SAFETY: within capacity; f32 has no invalid bit patterns and the caller
                // overwrites every value before reading it.
                #[allow(clippy::uninit_vec)]
                unsafe {
                    v.set_len(len)
                };
                v
            }
            None => uninit(len),
        }
    }
}

/// Parameter gradients per layer, members stacked: weight `[E, in, out]`, bias `[E, out]`;
/// and the input's `[E, n, in]` where asked for.
#[derive(Debug)]
pub struct HostGrads {
    pub weight: Vec<Vec<f32>>,
    pub bias: Vec<Vec<f32>>,
    pub input: Option<Vec<f32>>,
}

/// A single-threaded product into `dst` (see [`gemm_into`]).
///
/// # Safety
/// As [`gemm_into`].
unsafe fn gemm_one(dst: *mut f32, m: usize, n: usize, k: usize, a: Mat, b: Mat, acc: bool) {
    // SAFETY: the caller's contract.
    unsafe { gemm_into(dst, m, n, k, a, b, acc, gemm::Parallelism::None) }
}

/// (member, first row, end row) tasks: enough blocks per member for about `per_thread`
/// tasks per thread, none under 32 rows, each a multiple of 16 rows (gemm's widest kernel;
/// a ragged block runs a half-empty one).
fn row_tasks(members: usize, rows: usize) -> Vec<(usize, usize, usize)> {
    row_tasks_per(members, rows, 4, 2)
}

/// As [`row_tasks`], with blocks of at least `min_rows` rows (a ragged last block with
/// fewer joins the one before). The split follows the thread count, and gemm computes a
/// product of one row, or (with these operand layouts) of at most 256 outputs, by other
/// kernels that round differently; so that the bytes do not depend on the thread count,
/// every block has at least `min_rows` rows (chosen by the caller to stay clear of those
/// kernels) or is all the rows.
fn row_tasks_per(
    members: usize,
    rows: usize,
    per_thread: usize,
    min_rows: usize,
) -> Vec<(usize, usize, usize)> {
    let threads = rayon::current_num_threads().max(1);
    let per_member = (per_thread * threads)
        .div_ceil(members)
        .clamp(1, rows.div_ceil(32).max(1));
    let step = rows.div_ceil(per_member).max(min_rows).next_multiple_of(16);
    let mut starts: Vec<usize> = (0..rows).step_by(step).collect();
    if starts.len() > 1 && rows - starts[starts.len() - 1] < min_rows {
        starts.pop();
    }
    (0..members)
        .flat_map(|e| {
            let starts = starts.clone();
            let ends: Vec<usize> = starts.iter().skip(1).copied().chain([rows]).collect();
            starts.into_iter().zip(ends).map(move |(a, b)| (e, a, b))
        })
        .collect()
}

/// Makes `v` hold `len` values (contents unspecified), reusing its allocation when large
/// enough.
fn resize(v: &mut Vec<f32>, len: usize) {
    if v.capacity() < len {
        *v = uninit(len);
    } else {
        // SAFETY: within capacity; f32 has no invalid bit patterns and every caller
        // overwrites all `len` values before reading any.
        #[allow(clippy::uninit_vec)]
        unsafe {
            v.set_len(len)
        };
    }
}

impl<'a> HostNet<'a> {
    fn depth(&self) -> usize {
        self.sizes.len() - 1
    }

    /// Puts `input` (`[E, n, in]`, or `[n, in]` when `shared`) on the tape and gives it a
    /// buffer slot per layer.
    fn start(&self, tape: &mut Tape, input: &[f32], rows: usize, shared: bool) {
        let e = self.members;
        assert_eq!(
            input.len(),
            rows * self.sizes[0] * if shared { 1 } else { e },
            "host MLP input size"
        );
        tape.rows = rows;
        tape.shared_input = shared;
        tape.input.clear();
        tape.input.extend_from_slice(input);
        tape.out.resize_with(self.depth(), Vec::new);
        tape.sig.resize_with(self.depth() - 1, Vec::new);
    }

    /// The input of layer `l` for member `e`, `[n, sizes[l]]`.
    fn layer_input(&self, tape: &Tape, l: usize, e: usize) -> *const f32 {
        let n = tape.rows;
        if l == 0 {
            let stride = if tape.shared_input {
                0
            } else {
                n * self.sizes[0]
            };
            tape.input.as_ptr().wrapping_add(e * stride)
        } else {
            tape.out[l - 1].as_ptr().wrapping_add(e * n * self.sizes[l])
        }
    }

    /// Runs the network on `input` (`[E, n, in]`, or `[n, in]` for every member when
    /// `shared`), filling `tape`.
    pub fn forward(&self, input: &[f32], rows: usize, shared: bool, tape: &mut Tape) {
        let (e, depth) = (self.members, self.depth());
        self.start(tape, input, rows, shared);
        let tasks = row_tasks(e, rows);
        // A one-output layer's product has one column: gemm's small-matrix kernel takes
        // it up to 256 rows, so its blocks are at least 257 rows or all of them.
        let narrow_tasks = row_tasks_per(e, rows, 4, 257);
        let swish = self.act == Activation::Swish;
        for l in 0..depth {
            let (din, dout) = (self.sizes[l], self.sizes[l + 1]);
            let hidden = l + 1 < depth;
            resize(&mut tape.out[l], e * rows * dout);
            if hidden {
                resize(&mut tape.sig[l], if swish { e * rows * dout } else { 0 });
            }
            let srcs: Vec<Mat> = (0..e)
                .map(|m| Mat::rows(self.layer_input(tape, l, m), din))
                .collect();
            let out = Ptr(tape.out[l].as_mut_ptr());
            let sig = if hidden && swish {
                Ptr(tape.sig[l].as_mut_ptr())
            } else {
                Ptr(std::ptr::null_mut())
            };
            let layer = &self.layers[l];
            let tasks = if dout == 1 { &narrow_tasks } else { &tasks };
            tasks.par_iter().for_each(|&(m, r0, r1)| {
                let at = (m * rows + r0) * dout;
                let len = (r1 - r0) * dout;
                // SAFETY: tasks cover disjoint row ranges of the buffers sized above.
                let z = unsafe { std::slice::from_raw_parts_mut(out.at(at), len) };
                let w = Mat::rows(layer.weight[m].as_ptr(), dout);
                // SAFETY: source and weight views cover [r1 − r0, din] and [din, dout].
                unsafe {
                    gemm_one(
                        z.as_mut_ptr(),
                        r1 - r0,
                        dout,
                        din,
                        srcs[m].skip_rows(r0),
                        w,
                        false,
                    )
                };
                // The bias and the activation in one pass over the block, still in cache.
                let s = if hidden && swish {
                    // SAFETY: as above, for σ's buffer.
                    unsafe { std::slice::from_raw_parts_mut(sig.at(at), len) }
                } else {
                    &mut []
                };
                bias_act_forward(hidden.then_some(self.act), z, s, layer.bias[m]);
            });
        }
    }

    /// Gradients of every parameter from `grad_out` (∂loss/∂output, `[E, n, out]`), and of
    /// the input when `want_input` (not for a shared input). The input-gradient buffers
    /// come from, and go back to, the tape.
    pub fn backward(&self, tape: &mut Tape, grad_out: Vec<f32>, want_input: bool) -> HostGrads {
        self.backward_with(tape, grad_out, want_input, true)
    }

    /// [`HostNet::backward`] of the input alone (a network held constant): no parameter
    /// gradients are computed, and those of the result are empty.
    pub fn input_gradient(&self, tape: &mut Tape, grad_out: Vec<f32>) -> Vec<f32> {
        self.backward_with(tape, grad_out, true, false)
            .input
            .expect("asked for")
    }

    fn backward_with(
        &self,
        tape: &mut Tape,
        grad_out: Vec<f32>,
        want_input: bool,
        want_params: bool,
    ) -> HostGrads {
        let (e, depth, n) = (self.members, self.depth(), tape.rows);
        assert_eq!(
            grad_out.len(),
            e * n * self.sizes[depth],
            "host MLP grad size"
        );
        assert!(
            !(want_input && tape.shared_input),
            "input gradient of a shared input"
        );
        let mut weight = vec![Vec::new(); depth];
        let mut bias = vec![Vec::new(); depth];
        let mut g = grad_out;
        // Backward has two products per member in each section: with many members, one
        // task of each per member balances the threads as well as blocks would, with less
        // repacking (the ensemble, when it trained through here: 43.4 → 43.9 steps/s); with
        // few, blocks are still needed (CQL's two critics, likewise: 4.4 updates/s with one
        // block each, 5.4 with four).
        let threads = rayon::current_num_threads().max(1);
        let per = if e >= 2 * threads { 2 } else { 4 };
        // The input-gradient products are [rows, din]: blocks of enough rows that none has
        // 256 outputs or fewer (see row_tasks_per).
        let narrowest = (0..depth)
            .filter(|&l| l > 0 || want_input)
            .map(|l| self.sizes[l])
            .min()
            .unwrap_or(1)
            .max(1);
        let row_blocks = row_tasks_per(e, n, per, 256 / narrowest + 1);
        // Many rows: the weight gradient's sum over rows runs as fixed chunks of rows
        // (partial products added in chunk order: the same bytes on any thread count), so
        // that no task repacks all of g; few rows: as blocks of the gradient's rows.
        let k_chunks: Vec<(usize, usize)> = if n > 2 * K_CHUNK {
            (0..n)
                .step_by(K_CHUNK)
                .map(|k| (k, (k + K_CHUNK).min(n)))
                .collect()
        } else {
            Vec::new()
        };
        for l in (0..depth).rev() {
            let (din, dout) = (self.sizes[l], self.sizes[l + 1]);
            let need_input = l > 0 || want_input;
            let (mut dw, mut db) = if want_params {
                (uninit(e * din * dout), uninit(e * dout))
            } else {
                (Vec::new(), Vec::new())
            };
            let mut dx = if need_input {
                tape.take_spare(e * n * din)
            } else {
                Vec::new()
            };
            let mut partial = if k_chunks.is_empty() || !want_params {
                Vec::new()
            } else {
                uninit(e * k_chunks.len() * din * dout)
            };
            // One parallel section for the three products of this layer: weight-gradient
            // blocks, bias sums per member, input-gradient blocks of rows.
            enum Task {
                Weight(usize, usize, usize),
                WeightPart(usize, usize),
                Bias(usize),
                Input(usize, usize, usize),
            }
            let mut tasks: Vec<Task> = Vec::new();
            if want_params {
                if k_chunks.is_empty() {
                    let w_blocks = row_tasks_per(e, din, per, 2);
                    tasks.extend(w_blocks.iter().map(|&(m, a, b)| Task::Weight(m, a, b)));
                } else {
                    tasks
                        .extend((0..e).flat_map(|m| {
                            (0..k_chunks.len()).map(move |c| Task::WeightPart(m, c))
                        }));
                }
                tasks.extend((0..e).map(Task::Bias));
            }
            if need_input {
                tasks.extend(row_blocks.iter().map(|&(m, a, b)| Task::Input(m, a, b)));
            }
            let (dwp, dbp, dxp, pp) = (
                Ptr(dw.as_mut_ptr()),
                Ptr(db.as_mut_ptr()),
                Ptr(dx.as_mut_ptr()),
                Ptr(partial.as_mut_ptr()),
            );
            let srcs: Vec<Mat> = (0..e)
                .map(|m| Mat::cols(self.layer_input(tape, l, m), din))
                .collect();
            let gs = &g;
            let layer = &self.layers[l];
            let act = self.act;
            let tape_ref = &*tape;
            let chunks = &k_chunks;
            tasks.par_iter().for_each(|t| match *t {
                Task::Weight(m, i0, i1) => {
                    let gm = Mat::rows(gs.as_ptr().wrapping_add(m * n * dout), dout);
                    // SAFETY: a disjoint block of dW; srcᵀ is [din, n], g is [n, dout].
                    unsafe {
                        gemm_one(
                            dwp.at((m * din + i0) * dout),
                            i1 - i0,
                            dout,
                            n,
                            srcs[m].skip_rows(i0),
                            gm,
                            false,
                        )
                    };
                }
                Task::WeightPart(m, c) => {
                    let (k0, k1) = chunks[c];
                    let gm = Mat::rows(gs.as_ptr().wrapping_add((m * n + k0) * dout), dout);
                    // Columns k0.. of srcᵀ are rows k0.. of the source.
                    let src = Mat {
                        ptr: srcs[m].ptr.wrapping_add(k0 * din),
                        ..srcs[m]
                    };
                    let at = (m * chunks.len() + c) * din * dout;
                    // SAFETY: chunk c's own partial product; srcᵀ [din, k1 − k0], g [k1 − k0, dout].
                    unsafe { gemm_one(pp.at(at), din, dout, k1 - k0, src, gm, false) };
                }
                Task::Bias(m) => {
                    // SAFETY: member m's own row of db.
                    let acc = unsafe { std::slice::from_raw_parts_mut(dbp.at(m * dout), dout) };
                    acc.fill(0.0);
                    for row in gs[m * n * dout..(m + 1) * n * dout].chunks_exact(dout) {
                        acc.iter_mut().zip(row).for_each(|(a, v)| *a += v);
                    }
                }
                Task::Input(m, r0, r1) => {
                    let at = (m * n + r0) * din;
                    let gm = Mat::rows(gs.as_ptr().wrapping_add((m * n + r0) * dout), dout);
                    let wt = Mat::cols(layer.weight[m].as_ptr(), dout);
                    // SAFETY: a disjoint block of rows of dx; g [r1 − r0, dout], Wᵀ [dout, din].
                    unsafe { gemm_one(dxp.at(at), r1 - r0, din, dout, gm, wt, false) };
                    if l > 0 {
                        let len = (r1 - r0) * din;
                        // SAFETY: the block just written.
                        let d = unsafe { std::slice::from_raw_parts_mut(dxp.at(at), len) };
                        let h = &tape_ref.out[l - 1][at..at + len];
                        let s = if act == Activation::Swish {
                            &tape_ref.sig[l - 1][at..at + len]
                        } else {
                            &[]
                        };
                        act_backward(act, d, s, h);
                    }
                }
            });
            if want_params && !k_chunks.is_empty() {
                // dW = Σ over chunks, in chunk order, in parallel over blocks of dW.
                let per = din * dout;
                let nc = k_chunks.len();
                dw.par_chunks_mut(per)
                    .enumerate()
                    .flat_map(|(m, d)| {
                        d.par_chunks_mut(SUM_BLOCK)
                            .enumerate()
                            .map(move |(j, d)| (m, j, d))
                    })
                    .for_each(|(m, j, d)| {
                        let base = m * nc * per + j * SUM_BLOCK;
                        d.copy_from_slice(&partial[base..base + d.len()]);
                        for c in 1..nc {
                            let p = &partial[base + c * per..base + c * per + d.len()];
                            d.iter_mut().zip(p).for_each(|(a, v)| *a += v);
                        }
                    });
            }
            weight[l] = dw;
            bias[l] = db;
            tape.spare.push(std::mem::replace(&mut g, dx));
        }
        let input = if want_input {
            Some(g)
        } else {
            tape.spare.push(g);
            None
        };
        tape.spare.retain(|v| v.capacity() > 0);
        tape.spare.truncate(2);
        HostGrads {
            weight,
            bias,
            input,
        }
    }
}

/// Rows per partial product of a long weight-gradient sum.
const K_CHUNK: usize = 1024;
/// Values per task of the partial sums' reduction.
const SUM_BLOCK: usize = 1 << 14;
