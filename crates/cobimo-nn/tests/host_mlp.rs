//! The host MLP against candle's autograd of the same network: outputs, every parameter
//! gradient and the input gradient, for ensembles and shared inputs, ReLU and Swish.

use candle_core::{Device, Tensor};
use cobimo_nn::host_mlp::{HostLayer, HostNet, Tape, with_host_slices};
use cobimo_nn::{Activation, EnsembleMlp};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

fn randn(rng: &mut ChaCha8Rng, shape: &[usize]) -> Tensor {
    cobimo_nn::init::standard_normal(rng, shape, &Device::Cpu).unwrap()
}

fn host(t: &Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1().unwrap()
}

fn assert_close(what: &str, got: &[f32], want: &[f32]) {
    assert_eq!(got.len(), want.len(), "{what}: lengths");
    let scale = want.iter().fold(0f32, |m, v| m.max(v.abs())).max(1e-6);
    let err = got
        .iter()
        .zip(want)
        .fold(0f32, |m, (a, b)| m.max((a - b).abs()));
    assert!(
        err / scale < 2e-5,
        "{what}: max error {err} against scale {scale}"
    );
}

/// Runs the host forward/backward of `net` and compares with autograd on
/// `sum(output ⊙ weights)`.
fn check(members: usize, sizes: &[usize], act: Activation, rows: usize, shared: bool) {
    let what = format!("E={members} {sizes:?} {act:?} rows={rows} shared={shared}");
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let net = EnsembleMlp::new(&mut rng, members, sizes, act, &Device::Cpu).unwrap();
    // Non-zero biases, so that their role is tested too.
    for l in &net.layers {
        l.bias.set(&randn(&mut rng, l.bias.dims())).unwrap();
    }
    let x = if shared {
        randn(&mut rng, &[rows, sizes[0]])
    } else {
        randn(&mut rng, &[members, rows, sizes[0]])
    };
    let x_var = candle_core::Var::from_tensor(&x).unwrap();
    let x_in = if shared {
        x_var
            .as_tensor()
            .unsqueeze(0)
            .unwrap()
            .repeat((members, 1, 1))
            .unwrap()
    } else {
        x_var.as_tensor().clone()
    };
    let y = net.forward(&x_in).unwrap();
    let weights = randn(&mut rng, y.dims());
    let grads = (&y * &weights)
        .unwrap()
        .sum_all()
        .unwrap()
        .backward()
        .unwrap();

    let tensors: Vec<&Tensor> = net
        .layers
        .iter()
        .flat_map(|l| [l.weight.as_tensor(), l.bias.as_tensor()])
        .collect();
    let depth = sizes.len() - 1;
    let (out, hg) = with_host_slices(&tensors, |s| {
        let layers = (0..depth)
            .map(|l| {
                let (din, dout) = (sizes[l], sizes[l + 1]);
                HostLayer {
                    weight: (0..members)
                        .map(|m| &s[2 * l][m * din * dout..(m + 1) * din * dout])
                        .collect(),
                    bias: (0..members)
                        .map(|m| &s[2 * l + 1][m * dout..(m + 1) * dout])
                        .collect(),
                }
            })
            .collect();
        let hn = HostNet {
            sizes: sizes.to_vec(),
            members,
            act,
            layers,
        };
        let mut tape = Tape::default();
        // Twice on one tape: reuse must not leave anything stale.
        hn.forward(
            &host(&randn(&mut ChaCha8Rng::seed_from_u64(9), x.dims())),
            rows,
            shared,
            &mut tape,
        );
        hn.forward(&host(&x), rows, shared, &mut tape);
        let out = tape.output().to_vec();
        let hg = hn.backward(&mut tape, host(&weights), !shared);
        check_train_pass(
            &hn,
            &host(&x),
            rows,
            shared,
            &out,
            &host(&weights),
            &hg,
            &what,
        );
        (out, hg)
    })
    .expect("CPU f32 tensors");
    assert_close(&format!("output {what}"), &out, &host(&y));
    for (l, layer) in net.layers.iter().enumerate() {
        let gw = grads.get(layer.weight.as_tensor()).unwrap();
        let gb = grads.get(layer.bias.as_tensor()).unwrap();
        assert_close(&format!("dW{l} {what}"), &hg.weight[l], &host(gw));
        assert_close(&format!("db{l} {what}"), &hg.bias[l], &host(gb));
    }
    if !shared {
        let gx = grads.get(x_var.as_tensor()).unwrap();
        assert_close(&format!("dx {what}"), hg.input.as_ref().unwrap(), &host(gx));
    } else {
        assert!(hg.input.is_none());
    }
}

/// `f` on a pool of `threads` threads.
fn in_pool<R: Send>(threads: usize, f: impl FnOnce() -> R + Send) -> R {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap()
        .install(f)
}

/// Every layer's gradients close to `want`'s, byte for byte where `exact`; and the same
/// bytes as the first thread count's (kept in `first`).
fn check_grads(
    got: cobimo_nn::host_mlp::HostGrads,
    want: &cobimo_nn::host_mlp::HostGrads,
    exact: bool,
    first: &mut Option<cobimo_nn::host_mlp::HostGrads>,
    what: &str,
) {
    assert!(got.input.is_none());
    for l in 0..want.weight.len() {
        if exact {
            assert_eq!(got.weight[l], want.weight[l], "{what}: dW{l}");
            assert_eq!(got.bias[l], want.bias[l], "{what}: db{l}");
        } else {
            assert_close(&format!("dW{l} {what}"), &got.weight[l], &want.weight[l]);
            assert_close(&format!("db{l} {what}"), &got.bias[l], &want.bias[l]);
        }
    }
    match first {
        None => *first = Some(got),
        Some(f) => {
            assert_eq!(f.weight, got.weight, "{what}: dW against 1 thread");
            assert_eq!(f.bias, got.bias, "{what}: db against 1 thread");
        }
    }
}

/// [`HostNet::train_pass`] with a head that hands back `grad_out`: the layer-by-layer
/// passes' output exactly and their parameter gradients to rounding, the head called once
/// per block, in order, with that block's output, and the same bytes on any thread count;
/// then [`HostNet::train_pass_whole`] likewise.
#[allow(clippy::too_many_arguments)]
fn check_train_pass(
    hn: &HostNet,
    x: &[f32],
    rows: usize,
    shared: bool,
    out: &[f32],
    grad_out: &[f32],
    want: &cobimo_nn::host_mlp::HostGrads,
    what: &str,
) {
    let width = *hn.sizes.last().unwrap();
    for block_rows in [1, 16, 128] {
        let mut first: Option<cobimo_nn::host_mlp::HostGrads> = None;
        for threads in [1, 2, 3] {
            let mut tape = Tape::default();
            let (got, blocks) = in_pool(threads, || {
                hn.train_pass(x, rows, shared, &mut tape, block_rows, |blk| {
                    let at = (blk.member * rows + blk.first_row) * width;
                    blk.grad
                        .copy_from_slice(&grad_out[at..at + blk.output.len()]);
                    (at, blk.output.to_vec())
                })
            });
            let what = format!("train_pass ({threads} threads, blocks of {block_rows}) {what}");
            let mut next = 0;
            for (at, o) in &blocks {
                assert_eq!(*at, next, "{what}: blocks out of order");
                let r = at / width % rows;
                assert!(
                    o.len() == block_rows.min(rows - r) * width,
                    "{what}: a block of {} rows at row {r}",
                    o.len() / width
                );
                assert_close(&format!("output {what}"), o, &out[*at..*at + o.len()]);
                next += o.len();
            }
            assert_eq!(next, out.len(), "{what}: blocks cover every row");
            check_grads(got, want, false, &mut first, &what);
        }
    }
    // The whole-output head: the layer-by-layer passes' bytes where they chunk the
    // weight gradient's sum over rows (the same partials, added in the same order), close
    // elsewhere; the same bytes on any thread count.
    let mut first: Option<cobimo_nn::host_mlp::HostGrads> = None;
    for threads in [1, 2, 3] {
        let mut tape = Tape::default();
        let (got, seen) = in_pool(threads, || {
            hn.train_pass_whole(x, rows, shared, &mut tape, |o, g| {
                g.copy_from_slice(grad_out);
                o.to_vec()
            })
        });
        let what = format!("train_pass_whole ({threads} threads) {what}");
        assert_eq!(seen, out, "{what}: output");
        check_grads(got, want, rows > 2048, &mut first, &what);
    }
}

#[test]
fn host_mlp_equals_autograd() {
    for act in [Activation::Relu, Activation::Swish] {
        check(1, &[5, 16, 16, 3], act, 37, false);
        check(7, &[14, 20, 20, 20, 24], act, 64, false);
        check(2, &[20, 32, 32, 1], act, 300, true);
        // Enough rows for the weight gradient's chunked sum over rows (ragged last chunk).
        check(2, &[20, 32, 32, 1], act, 4500, true);
        // Fewer rows than any block, one row, and a single layer.
        check(3, &[4, 8, 2], act, 1, false);
        check(2, &[6, 5], act, 40, false);
    }
}
