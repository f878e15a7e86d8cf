//! The fused affine op against the stock-candle composition it replaces: same values, same
//! gradients for input, weight and bias, plain and batched, with every activation.

use candle_core::{Device, Tensor, Var};
use cobimo_nn::Activation;
use cobimo_nn::ops::{affine, affine_reference};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

fn randn(rng: &mut ChaCha8Rng, shape: &[usize]) -> Tensor {
    cobimo_nn::init::standard_normal(rng, shape, &Device::Cpu).unwrap()
}

fn max_rel(a: &Tensor, b: &Tensor) -> f32 {
    let diff = (a - b)
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    let scale = b
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap()
        .max(1e-6);
    diff / scale
}

/// Runs `f` on fresh Vars (x tracked or not), a loss that weights every output
/// differently, and returns (output, [dx], dw, db).
fn run(
    f: fn(&Tensor, &Tensor, &Tensor, Option<Activation>) -> cobimo_nn::Result<Tensor>,
    shapes: (&[usize], &[usize], &[usize]),
    act: Option<Activation>,
    track_x: bool,
) -> (Tensor, Option<Tensor>, Tensor, Tensor) {
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let x = Var::from_tensor(&randn(&mut rng, shapes.0)).unwrap();
    let w = Var::from_tensor(&randn(&mut rng, shapes.1)).unwrap();
    let b = Var::from_tensor(&randn(&mut rng, shapes.2)).unwrap();
    let xin = if track_x {
        x.as_tensor().clone()
    } else {
        x.as_tensor().detach()
    };
    let y = f(&xin, w.as_tensor(), b.as_tensor(), act).unwrap();
    let weights = randn(&mut rng, y.dims());
    let loss = (&y * &weights).unwrap().sum_all().unwrap();
    let g = loss.backward().unwrap();
    (
        y,
        g.get(x.as_tensor()).cloned(),
        g.get(w.as_tensor()).unwrap().clone(),
        g.get(b.as_tensor()).unwrap().clone(),
    )
}

#[test]
fn fused_affine_equals_the_composition() {
    let cases: [(&[usize], &[usize], &[usize]); 3] = [
        (&[37, 5], &[5, 9], &[9]),
        (&[300, 64], &[64, 48], &[48]),
        (&[7, 41, 14], &[7, 14, 20], &[7, 1, 20]),
    ];
    for shapes in cases {
        for act in [None, Some(Activation::Relu), Some(Activation::Swish)] {
            for track_x in [true, false] {
                let (y1, dx1, dw1, db1) = run(affine, shapes, act, track_x);
                let (y2, dx2, dw2, db2) = run(affine_reference, shapes, act, track_x);
                let what = format!("{shapes:?} {act:?} track_x={track_x}");
                assert_eq!(y1.dims(), y2.dims(), "{what}");
                assert!(
                    max_rel(&y1, &y2) < 1e-5,
                    "output {what}: {}",
                    max_rel(&y1, &y2)
                );
                assert!(
                    max_rel(&dw1, &dw2) < 1e-5,
                    "dw {what}: {}",
                    max_rel(&dw1, &dw2)
                );
                assert!(
                    max_rel(&db1, &db2) < 1e-5,
                    "db {what}: {}",
                    max_rel(&db1, &db2)
                );
                assert_eq!(db1.dims(), db2.dims(), "{what}");
                match (dx1, dx2) {
                    (Some(a), Some(b)) => assert!(max_rel(&a, &b) < 1e-5, "dx {what}"),
                    (None, None) => assert!(!track_x),
                    (a, b) => panic!(
                        "dx presence differs for {what}: {} {}",
                        a.is_some(),
                        b.is_some()
                    ),
                }
            }
        }
    }
}

#[test]
fn mismatched_shapes_are_errors() {
    let z = |s: &[usize]| Tensor::zeros(s, candle_core::DType::F32, &Device::Cpu).unwrap();
    assert!(affine(&z(&[4, 3]), &z(&[2, 5]), &z(&[5]), None).is_err());
    assert!(affine(&z(&[2, 4, 3]), &z(&[3, 3, 5]), &z(&[2, 1, 5]), None).is_err());
}

/// Fitted on two of three rows, the normaliser standardises every row by those two's
/// mean and (population) spread, on the host as on the device; a constant column keeps
/// its scale.
#[test]
fn the_normaliser_standardises_by_the_rows_it_was_fitted_on() {
    let values = [1.0f32, 5.0, 3.0, 5.0, 100.0, 7.0];
    let norm = cobimo_nn::Normalizer::fit(&values, 2, &[0, 1]);
    assert_eq!(norm.mean, [2.0, 5.0]);
    assert_eq!(norm.std, [1.0, 1.0]);
    let host = norm.standardise(&values);
    assert_eq!(host, [-1.0, 0.0, 1.0, 0.0, 98.0, 2.0]);
    let device = norm.apply_host(&values, &Device::Cpu).unwrap();
    assert_eq!(device.dims(), [3, 2]);
    assert_eq!(
        device.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
        host
    );
}
