//! Random damage to the files of every kind of model (an ensemble, a CVAE, a learner): the
//! loaders answer with a model or an error, never a panic. `cargo xtask fuzz` runs it for
//! longer (`PROPTEST_CASES`).

use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use candle_core::Device;
use cobimo_cql::{AlgoConfig, BcConfig};
use cobimo_cvae::{Cvae, CvaeConfig};
use cobimo_data::Direction;
use cobimo_env::{SyntheticConfig, synthetic_dataset};
use cobimo_models::{Ensemble, EnsembleConfig};
use proptest::prelude::*;

/// A saved model: its kind, its folder and its files.
type Saved = (&'static str, PathBuf, Vec<&'static str>);

/// One saved model of each kind, made once.
fn saved() -> &'static [Saved] {
    static SAVED: OnceLock<(tempfile::TempDir, Vec<Saved>)> = OnceLock::new();
    &SAVED
        .get_or_init(|| {
            let dir = tempfile::tempdir().unwrap();
            let (od, ad) = (3, 2);
            let ens = EnsembleConfig {
                members: 2,
                elites: 1,
                hidden: vec![8],
                weight_decay: vec![0.0, 0.0],
                ..Default::default()
            };
            let e = Ensemble::new(od, ad, Direction::Forward, &ens, 0, &Device::Cpu).unwrap();
            let ens_dir = dir.path().join("ensemble");
            std::fs::create_dir_all(&ens_dir).unwrap();
            e.save(&ens_dir).unwrap();

            let data = synthetic_dataset(
                &SyntheticConfig {
                    obs_dim: od,
                    act_dim: ad,
                    rows: 64,
                    horizon: 16,
                },
                0,
            )
            .unwrap();
            let cvae = CvaeConfig {
                hidden: vec![8],
                iterations: 2,
                batch_size: 8,
                ..Default::default()
            };
            let c = Cvae::train(&data, Direction::Forward, &cvae, 0, &Device::Cpu).unwrap();
            let cvae_dir = dir.path().join("cvae");
            std::fs::create_dir_all(&cvae_dir).unwrap();
            c.save(&cvae_dir).unwrap();

            let bc = AlgoConfig::Bc(BcConfig {
                hidden: vec![8],
                ..Default::default()
            });
            let mut l = cobimo_cql::build(&bc, od, ad, 0, &Device::Cpu).unwrap();
            let learner_dir = dir.path().join("learner");
            std::fs::create_dir_all(&learner_dir).unwrap();
            cobimo_cql::save(l.as_mut(), &learner_dir).unwrap();

            let files = |d: &Path| {
                let mut f: Vec<&'static str> = std::fs::read_dir(d)
                    .unwrap()
                    .map(|e| &*e.unwrap().file_name().to_string_lossy().to_string().leak())
                    .collect();
                f.sort();
                f
            };
            let list = vec![
                ("ensemble", ens_dir.clone(), files(&ens_dir)),
                ("cvae", cvae_dir.clone(), files(&cvae_dir)),
                ("learner", learner_dir.clone(), files(&learner_dir)),
            ];
            (dir, list)
        })
        .1
}

fn load(kind: &str, dir: &Path) -> Result<(), String> {
    let dev = Device::Cpu;
    match kind {
        "ensemble" => Ensemble::load(dir, &dev)
            .map(drop)
            .map_err(|e| e.to_string()),
        "cvae" => Cvae::load(dir, &dev).map(drop).map_err(|e| e.to_string()),
        _ => cobimo_cql::load(dir, &dev)
            .map(drop)
            .map_err(|e| e.to_string()),
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(
        std::env::var("PROPTEST_CASES").ok().and_then(|c| c.parse().ok()).unwrap_or(96)
    ))]

    #[test]
    fn damaged_model_files_never_panic_a_loader(
        which in 0usize..3,
        file in any::<prop::sample::Index>(),
        at in any::<prop::sample::Index>(),
        bytes in prop::collection::vec(any::<u8>(), 0..12),
        truncate in any::<bool>(),
    ) {
        let (kind, src, files) = &saved()[which];
        let work = tempfile::tempdir().unwrap();
        for f in files {
            std::fs::copy(src.join(f), work.path().join(f)).unwrap();
        }
        prop_assert!(load(kind, work.path()).is_ok(), "{kind}: the undamaged copy must load");
        let target = work.path().join(file.get(files));
        let mut data = std::fs::read(&target).unwrap();
        let i = at.index(data.len().max(1));
        if truncate {
            data.truncate(i);
        } else {
            for (k, b) in bytes.iter().enumerate() {
                if let Some(x) = data.get_mut(i + k) {
                    *x = *b;
                }
            }
        }
        std::fs::write(&target, &data).unwrap();
        let got = catch_unwind(AssertUnwindSafe(|| load(kind, work.path())));
        prop_assert!(got.is_ok(), "{kind}: loading a damaged {} panicked", file.get(files));
    }
}
