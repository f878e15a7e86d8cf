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

/// One block of rows of one member, handed to the loss head of [`HostNet::train_pass`].
pub struct HeadBlock<'t> {
    pub member: usize,
    /// The block's first row within the member's rows.
    pub first_row: usize,
    /// The network's output on the block, `[rows, out]`.
    pub output: &'t [f32],
    /// ∂loss/∂output on the block, for the head to write (every value).
    pub grad: &'t mut [f32],
}

impl HostNet<'_> {
    /// Forward pass, loss head and parameter gradients in one parallel section with no
    /// barrier between layers: each (member, block of rows) runs forward through every
    /// layer, `head` on its output and the input-gradient chain back to the first layer as
    /// one task, its activations still in that core's cache; once a member's blocks are
    /// done, one task per layer forms its weight and bias gradients over all the member's
    /// rows. The layer-by-layer [`HostNet::forward`] + [`HostNet::backward`] waited for
    /// the slowest task at every layer (the ensemble step had eleven such barriers).
    ///
    /// Members are cut into blocks of `block_rows` rows (the last may be shorter; the head
    /// sees exactly these). Pass a fixed number, not one derived from the thread count:
    /// gemm picks its kernel by shape (a small-matrix one below 256 outputs), so the
    /// bytes depend on the blocks, and with fixed blocks they are the same on any thread
    /// count. Where those kernels agree (the ensemble's 7 × 256 rows, blocks of 128) the
    /// result is that of [`HostNet::forward`] + [`HostNet::backward`] byte for byte; in
    /// general it agrees to rounding (`tests/host_mlp.rs`). Returns the gradients (no
    /// input gradient) and the head's values in (member, block) order.
    pub fn train_pass<T: Send>(
        &self,
        input: &[f32],
        rows: usize,
        shared: bool,
        tape: &mut Tape,
        block_rows: usize,
        head: impl Fn(HeadBlock<'_>) -> T + Sync,
    ) -> (HostGrads, Vec<T>) {
        let pass = BlockPass::new(self, input, rows, shared, tape, block_rows, false);
        let values: Vec<std::sync::Mutex<Option<T>>> =
            pass.blocks.iter().map(|_| Default::default()).collect();
        let pending = pass.pending();
        let (pass_ref, head, values, pending) = (&pass, &head, &values, &pending);
        rayon::scope(|s| {
            for (i, &(m, r0, r1)) in pass_ref.blocks.iter().enumerate() {
                s.spawn(move |s| {
                    pass_ref.forward_block(m, r0, r1);
                    // SAFETY: this task's own block.
                    let (output, grad) = unsafe { pass_ref.last_layer(m, r0, r1) };
                    let v = head(HeadBlock {
                        member: m,
                        first_row: r0,
                        output,
                        grad,
                    });
                    *values[i].lock().expect("no task panicked") = Some(v);
                    pass_ref.backward_block(m, r0, r1, None);
                    if pending[m].fetch_sub(1, AcqRel) == 1 {
                        pass_ref.spawn_member_params(s, m);
                    }
                });
            }
        });
        let values = values
            .iter()
            .map(|v| {
                v.lock()
                    .expect("no task panicked")
                    .take()
                    .expect("every block ran")
            })
            .collect();
        (pass.finish(), values)
    }

    /// [`HostNet::train_pass`] for a loss head that needs the whole output at once (CQL's
    /// log-sum-exp over each state's sampled actions, which lie far apart): the forward
    /// chains of every block in one parallel section, `head` on the calling thread, then
    /// the backward chains in a second. Blocks are [`K_CHUNK`] rows; with more than
    /// 2·[`K_CHUNK`] rows each chain also forms its block's partial weight gradients
    /// while its gradient rows are in cache, and once a member's blocks are done one task
    /// per layer adds them in block order — the sums [`HostNet::backward`] forms, so the
    /// bytes are its bytes (with fewer rows one product per layer and member spans all
    /// rows). `head` gets the output `[E, n, out]` and writes every value of
    /// ∂loss/∂output.
    pub fn train_pass_whole<R>(
        &self,
        input: &[f32],
        rows: usize,
        shared: bool,
        tape: &mut Tape,
        head: impl FnOnce(&[f32], &mut [f32]) -> R,
    ) -> (HostGrads, R) {
        let chunked = rows > 2 * K_CHUNK;
        let pass = BlockPass::new(self, input, rows, shared, tape, K_CHUNK, chunked);
        let pass_ref = &pass;
        rayon::scope(|s| {
            for &(m, r0, r1) in &pass_ref.blocks {
                s.spawn(move |_| pass_ref.forward_block(m, r0, r1));
            }
        });
        let value = {
            // SAFETY: between the two parallel sections.
            let (output, grad) = unsafe { pass.last_layer_all() };
            head(output, grad)
        };
        let pending = pass.pending();
        let pending = &pending;
        rayon::scope(|s| {
            for (i, &(m, r0, r1)) in pass_ref.blocks.iter().enumerate() {
                s.spawn(move |s| {
                    let chunk = chunked.then_some(i % pass_ref.blocks_per_member);
                    pass_ref.backward_block(m, r0, r1, chunk);
                    if pending[m].fetch_sub(1, AcqRel) == 1 {
                        pass_ref.spawn_member_params(s, m);
                    }
                });
            }
        });
        (pass.finish(), value)
    }
}

/// The buffers of one [`HostNet::train_pass`] as raw pointers for its tasks, and what
/// each task does. Tasks write disjoint (member, rows) ranges of buffers sized in
/// [`BlockPass::new`], and read only what tasks before them wrote (a block's own earlier
/// layers, a member's finished blocks).
struct BlockPass<'p, 'a> {
    net: &'p HostNet<'a>,
    n: usize,
    shared: bool,
    blocks: Vec<(usize, usize, usize)>,
    blocks_per_member: usize,
    input: Ptr,
    out: Vec<Ptr>,
    sig: Vec<Ptr>,
    grad: Vec<Ptr>,
    /// The gradients handed back, and per layer the blocks' partial weight gradients
    /// `[E, blocks, in, out]` when the sum over rows is chunked (else empty).
    weight: Vec<Vec<f32>>,
    bias: Vec<Vec<f32>>,
    partial: Vec<Vec<f32>>,
    dw: Vec<Ptr>,
    db: Vec<Ptr>,
    dp: Vec<Ptr>,
}

// SAFETY: the pointers address buffers that outlive every task, and tasks touch disjoint
// ranges (see the struct's comment).
unsafe impl Sync for BlockPass<'_, '_> {}

// SAFETY (every `Ptr::slice` below): the ranges follow the struct's comment — a task's
// own rows of member m, or a finished member's.
impl<'p, 'a> BlockPass<'p, 'a> {
    fn new(
        net: &'p HostNet<'a>,
        input: &[f32],
        n: usize,
        shared: bool,
        tape: &mut Tape,
        block_rows: usize,
        chunked: bool,
    ) -> Self {
        let (e, depth) = (net.members, net.depth());
        net.start(tape, input, n, shared);
        tape.grad.resize_with(depth, Vec::new);
        let swish = net.act == Activation::Swish;
        for l in 0..depth {
            let len = e * n * net.sizes[l + 1];
            resize(&mut tape.out[l], len);
            resize(&mut tape.grad[l], len);
            if l + 1 < depth {
                resize(&mut tape.sig[l], if swish { len } else { 0 });
            }
        }
        let step = block_rows.max(1);
        let blocks: Vec<(usize, usize, usize)> = (0..e)
            .flat_map(|m| (0..n).step_by(step).map(move |r| (m, r, (r + step).min(n))))
            .collect();
        let blocks_per_member = n.div_ceil(step);
        let params = |l: usize| net.sizes[l] * net.sizes[l + 1];
        let mut weight: Vec<Vec<f32>> = (0..depth).map(|l| uninit(e * params(l))).collect();
        let mut bias: Vec<Vec<f32>> = (0..depth).map(|l| uninit(e * net.sizes[l + 1])).collect();
        let mut partial: Vec<Vec<f32>> = (0..depth)
            .map(|l| {
                if chunked {
                    uninit(e * blocks_per_member * params(l))
                } else {
                    Vec::new()
                }
            })
            .collect();
        let ptrs = |v: &mut Vec<Vec<f32>>| v.iter_mut().map(|b| Ptr(b.as_mut_ptr())).collect();
        BlockPass {
            net,
            n,
            shared,
            blocks,
            blocks_per_member,
            input: Ptr(tape.input.as_mut_ptr()),
            out: ptrs(&mut tape.out),
            sig: ptrs(&mut tape.sig),
            grad: ptrs(&mut tape.grad),
            dw: ptrs(&mut weight),
            db: ptrs(&mut bias),
            dp: ptrs(&mut partial),
            weight,
            bias,
            partial,
        }
    }

    /// Blocks still to run, per member.
    fn pending(&self) -> Vec<AtomicUsize> {
        (0..self.net.members)
            .map(|_| AtomicUsize::new(self.blocks_per_member))
            .collect()
    }

    /// The input of layer `l` for member `m` from row `r`.
    fn layer_input(&self, l: usize, m: usize, r: usize) -> *const f32 {
        let din = self.net.sizes[l];
        if l > 0 {
            self.out[l - 1].at((m * self.n + r) * din)
        } else if self.shared {
            self.input.at(r * din)
        } else {
            self.input.at((m * self.n + r) * din)
        }
    }

    /// Rows r0..r1 of member m through every layer.
    fn forward_block(&self, m: usize, r0: usize, r1: usize) {
        let (net, nb) = (self.net, r1 - r0);
        let depth = net.depth();
        let swish = net.act == Activation::Swish;
        for l in 0..depth {
            let (din, dout) = (net.sizes[l], net.sizes[l + 1]);
            let hidden = l + 1 < depth;
            let at = (m * self.n + r0) * dout;
            let z = unsafe { self.out[l].slice(at, nb * dout) };
            let w = Mat::rows(net.layers[l].weight[m].as_ptr(), dout);
            // SAFETY: the input block is [nb, din], the weight [din, dout].
            unsafe {
                gemm_one(
                    z.as_mut_ptr(),
                    nb,
                    dout,
                    din,
                    Mat::rows(self.layer_input(l, m, r0), din),
                    w,
                    false,
                )
            };
            let s = if hidden && swish {
                unsafe { self.sig[l].slice(at, nb * dout) }
            } else {
                &mut []
            };
            bias_act_forward(hidden.then_some(net.act), z, s, net.layers[l].bias[m]);
        }
    }

    /// The output and its gradient on rows r0..r1 of member m.
    ///
    /// # Safety
    /// Only the task of that block may hold them, and not beyond the pass.
    unsafe fn last_layer<'x>(&self, m: usize, r0: usize, r1: usize) -> (&'x [f32], &'x mut [f32]) {
        let (depth, width) = (self.net.depth(), *self.net.sizes.last().expect("layers"));
        let (at, len) = ((m * self.n + r0) * width, (r1 - r0) * width);
        (unsafe { self.out[depth - 1].slice(at, len) }, unsafe {
            self.grad[depth - 1].slice(at, len)
        })
    }

    /// The whole output and its gradient.
    ///
    /// # Safety
    /// Only while no task runs, and not beyond the pass.
    unsafe fn last_layer_all<'x>(&self) -> (&'x [f32], &'x mut [f32]) {
        let (depth, width) = (self.net.depth(), *self.net.sizes.last().expect("layers"));
        let len = self.net.members * self.n * width;
        (unsafe { self.out[depth - 1].slice(0, len) }, unsafe {
            self.grad[depth - 1].slice(0, len)
        })
    }

    /// The input-gradient chain of rows r0..r1 of member m, from the output's gradient
    /// down to the first layer's; with `chunk`, also each layer's partial weight gradient
    /// over these rows (block `chunk` of the member).
    fn backward_block(&self, m: usize, r0: usize, r1: usize, chunk: Option<usize>) {
        let (net, nb, n) = (self.net, r1 - r0, self.n);
        let swish = net.act == Activation::Swish;
        for l in (0..net.depth()).rev() {
            let (din, dout) = (net.sizes[l], net.sizes[l + 1]);
            let g = Mat::rows(self.grad[l].at((m * n + r0) * dout), dout);
            if let Some(c) = chunk {
                let at = ((m * self.blocks_per_member + c) * din) * dout;
                // Columns r0.. of srcᵀ are rows r0.. of the source.
                let src = Mat::cols(self.layer_input(l, m, r0), din);
                // SAFETY: block c's own partial; srcᵀ [din, nb], g [nb, dout].
                unsafe { gemm_one(self.dp[l].at(at), din, dout, nb, src, g, false) };
            }
            if l == 0 {
                break;
            }
            let wt = Mat::cols(net.layers[l].weight[m].as_ptr(), dout);
            let at = (m * n + r0) * din;
            let d = unsafe { self.grad[l - 1].slice(at, nb * din) };
            // SAFETY: g [nb, dout], Wᵀ [dout, din] into the block's [nb, din].
            unsafe { gemm_one(d.as_mut_ptr(), nb, din, dout, g, wt, false) };
            let h = &*unsafe { self.out[l - 1].slice(at, nb * din) };
            let s: &[f32] = if swish {
                unsafe { self.sig[l - 1].slice(at, nb * din) }
            } else {
                &[]
            };
            act_backward(net.act, d, s, h);
        }
    }

    /// One task per layer for member m's weight and bias gradients, once its blocks are
    /// done.
    fn spawn_member_params<'s>(&'s self, s: &rayon::Scope<'s>, m: usize) {
        for l in 0..self.net.depth() {
            s.spawn(move |_| self.member_params(l, m));
        }
    }

    /// Layer l's weight gradient of member m over all its rows — the sum of its blocks'
    /// partials in block order where chunked, else one product — and its bias gradient.
    fn member_params(&self, l: usize, m: usize) {
        let (din, dout, n) = (self.net.sizes[l], self.net.sizes[l + 1], self.n);
        let per = din * dout;
        let dw = unsafe { self.dw[l].slice(m * per, per) };
        if self.partial[l].is_empty() {
            let g = Mat::rows(self.grad[l].at(m * n * dout), dout);
            let src = Mat::cols(self.layer_input(l, m, 0), din);
            // SAFETY: member m's block of dW; srcᵀ [din, n], g [n, dout].
            unsafe { gemm_one(dw.as_mut_ptr(), din, dout, n, src, g, false) };
        } else {
            let parts = &self.partial[l][m * self.blocks_per_member * per..];
            dw.copy_from_slice(&parts[..per]);
            for c in 1..self.blocks_per_member {
                let p = &parts[c * per..(c + 1) * per];
                dw.iter_mut().zip(p).for_each(|(a, v)| *a += v);
            }
        }
        let acc = unsafe { self.db[l].slice(m * dout, dout) };
        acc.fill(0.0);
        let g = unsafe { self.grad[l].slice(m * n * dout, n * dout) };
        for row in g.chunks_exact(dout) {
            acc.iter_mut().zip(row).for_each(|(a, v)| *a += v);
        }
    }

    fn finish(self) -> HostGrads {
        HostGrads {
            weight: self.weight,
            bias: self.bias,
            input: None,
        }
    }
}

/// Rows per partial product of a long weight-gradient sum.
const K_CHUNK: usize = 1024;
/// Values per task of the partial sums' reduction.
const SUM_BLOCK: usize = 1 << 14;

/// Runs `f` on one of the thread pool's workers (directly when already on one): the
/// parallel sections inside it then split work among the workers without each being
/// handed over from, and waited on by, an outside thread — a step has a few dozen.
pub fn on_pool<R: Send>(f: impl FnOnce() -> R + Send) -> R {
    if rayon::current_thread_index().is_some() {
        f()
    } else {
        rayon::join(f, || ()).0
    }
}

/// Whether learners run their steps as host passes for tensors on `device`: on the CPU,
/// unless `COBIMO_UNFUSED` asks for stock candle ops (what other devices run).
pub fn host_path(device: &candle_core::Device) -> bool {
    device.is_cpu() && !crate::ops::unfused()
}

/// Runs `f` on the host values of `tensors` when all are contiguous f32 on the CPU (and
/// the fused path is not switched off), else returns `None`.
pub fn with_host_slices<R>(tensors: &[&Tensor], f: impl FnOnce(&[&[f32]]) -> R) -> Option<R> {
    if crate::ops::unfused() {
        return None;
    }
    if !tensors
        .iter()
        .all(|t| t.device().is_cpu() && t.dtype() == DType::F32 && t.is_contiguous())
    {
        return None;
    }
    let guards: Vec<_> = tensors.iter().map(|t| t.storage_and_layout()).collect();
    let mut slices = Vec::with_capacity(guards.len());
    for (storage, layout) in &guards {
        let Storage::Cpu(cpu) = &**storage else {
            return None;
        };
        let data = cpu.as_slice::<f32>().ok()?;
        let (a, b) = layout.contiguous_offsets()?;
        slices.push(&data[a..b]);
    }
    Some(f(&slices))
}
