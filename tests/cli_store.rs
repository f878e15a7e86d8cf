//! End-to-end tests of the `cobimo` binary: `cobimo store` and the process's own manners (the
//! store's environment variable, a closed pipe).

mod common;

use std::path::Path;
use std::process::Command;

use cobimo_store::{Spec, Store};
use serde_json::{Value, json};

use common::{assert_clean_failure, cobimo, in_store, stderr, stdout};

fn small_store(root: &Path) -> (Store, Vec<cobimo_store::Artifact>) {
    let store = Store::open(root).unwrap();
    let make = |text: &'static str| {
        move |dir: &Path| -> std::io::Result<Value> {
            std::fs::write(dir.join("weights.bin"), text)?;
            Ok(json!({"loss": 1.0}))
        }
    };
    let data = store
        .put(
            &Spec::new("dataset", 1, &json!({"n": 1}), 0).unwrap(),
            make("data"),
        )
        .unwrap();
    let model = store
        .put(
            &Spec::new("dynamics", 1, &json!({"e": 7}), 0)
                .unwrap()
                .input(data.key()),
            make("model"),
        )
        .unwrap();
    let orphan = store
        .put(
            &Spec::new("dynamics", 1, &json!({"e": 5}), 0).unwrap(),
            make("orphan"),
        )
        .unwrap();
    (store, vec![data, model, orphan])
}

#[test]
fn store_ls_show_verify_gc() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("store");
    let (_, arts) = small_store(&root);
    let s = root.to_str().unwrap();

    let o = in_store(s, &["store", "ls"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        stdout(&o).contains("3 artifacts") && stdout(&o).contains("dynamics"),
        "{}",
        stdout(&o)
    );

    let prefix = &arts[1].key().to_string()[..10];
    let o = in_store(s, &["store", "show", prefix]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        stdout(&o).contains(&arts[0].key().to_string()),
        "show lists the inputs: {}",
        stdout(&o)
    );

    let o = in_store(s, &["store", "verify"]);
    assert!(
        o.status.success() && stdout(&o).contains("0 problems"),
        "{}",
        stdout(&o)
    );

    std::fs::write(arts[1].path("weights.bin"), "tampered").unwrap();
    let o = in_store(s, &["store", "verify"]);
    assert!(!o.status.success());
    assert!(
        stdout(&o).contains(&format!(
            "CORRUPT {}",
            arts[1].path("weights.bin").display()
        )),
        "{}",
        stdout(&o)
    );
    std::fs::write(arts[1].path("weights.bin"), "model").unwrap();

    let keep = arts[1].key().to_string();
    let o = in_store(s, &["store", "gc", "--keep", &keep, "--dry-run"]);
    assert!(
        stdout(&o).contains("would remove 1 artifacts"),
        "{}",
        stdout(&o)
    );
    assert!(arts[2].dir.exists());
    let o = in_store(s, &["store", "gc", "--keep", &keep]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(!arts[2].dir.exists() && arts[0].dir.exists() && arts[1].dir.exists());

    assert_clean_failure(&in_store(s, &["store", "show", "zzzz"]), &["zzzz"]);
    assert_clean_failure(
        &cobimo(&["--store", "/no/such/store", "store", "ls"]),
        &["/no/such/store"],
    );
}

#[test]
fn store_defaults_to_the_environment_variable() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("store");
    small_store(&root);
    let o = Command::new(env!("CARGO_BIN_EXE_cobimo"))
        .args(["store", "ls"])
        .env("COBIMO_STORE", &root)
        .output()
        .unwrap();
    assert!(stdout(&o).contains("3 artifacts"), "{}", stdout(&o));
}

#[test]
fn output_into_a_closed_pipe_ends_quietly() {
    // `cobimo bench --json … | head -0`: the reader is gone before the JSON is printed.
    use std::process::Stdio;
    let mut child = Command::new(env!("CARGO_BIN_EXE_cobimo"))
        .args([
            "--log-level",
            "warn",
            "bench",
            "--only",
            "env_steps_per_s/pendulum",
        ])
        .args(["--repeats", "1", "--json"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    drop(child.stdout.take());
    let out = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!stderr.contains("internal error"), "{stderr}");
    #[cfg(unix)]
    {
        use std::os::unix::process::ExitStatusExt;
        assert_eq!(
            out.status.signal(),
            Some(libc_sigpipe()),
            "{:?}",
            out.status
        );
    }
}

/// SIGPIPE's number (13 on Linux and the BSDs).
#[cfg(unix)]
fn libc_sigpipe() -> i32 {
    13
}
