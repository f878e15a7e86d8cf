//! [`HostNet::train_pass`] and [`HostNet::train_pass_whole`]: a whole training step —
//! forward, the caller's loss head, backward — as (member, block of rows) tasks with no
//! barrier between layers.

use super::*;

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
    /// the backward chains in a second. Blocks are `K_CHUNK` rows; with more than
    /// 2·`K_CHUNK` rows each chain also forms its block's partial weight gradients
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
