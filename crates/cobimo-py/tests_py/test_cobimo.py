"""The `cobimo` Python package end to end: a run, the store, tables as NumPy arrays, a
policy acting on batches (against its ONNX export in onnxruntime), and a cobimo policy
driving Gymnasium's own Pendulum-v1 to the returns `cobimo eval` reports.

Run by tests/py_package.rs with the freshly built extension on PYTHONPATH, the smoke config
in COBIMO_SMOKE and the cobimo binary in COBIMO_BIN.
"""
import json
import os
import subprocess

import gymnasium as gym
import numpy as np
import onnxruntime
import pytest

import cobimo

SMOKE = os.environ["COBIMO_SMOKE"]
BIN = os.environ["COBIMO_BIN"]


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    return str(tmp_path_factory.mktemp("store"))


@pytest.fixture(scope="module")
def summary(store):
    return cobimo.run(SMOKE, {"seed": 3}, store=store)


def test_a_run_returns_its_summary_and_caches(summary, store):
    assert np.isfinite(summary["score"])
    assert set(summary["keys"]) >= {"dataset", "buffer", "policy"}
    again = cobimo.run(SMOKE, {"seed": 3}, store=store)
    assert again["keys"] == summary["keys"]


def test_the_learners_lines_come_as_it_trains(summary, store):
    lines = []
    s = cobimo.run(SMOKE, {"seed": 3, "learner.steps": 80}, store=store, on_metrics=lines.append)
    assert s["keys"]["dataset"] == summary["keys"]["dataset"]
    policy = cobimo.Store(store).get(s["keys"]["policy"])
    with open(os.path.join(policy["dir"], "metrics.jsonl")) as f:
        assert lines == [json.loads(l) for l in f]
    assert [l["step"] for l in lines] == [20, 40, 60, 80]
    # A cached policy trains nothing, so nothing comes; an exception stops the run.
    again = []
    cobimo.run(SMOKE, {"seed": 3, "learner.steps": 80}, store=store, on_metrics=again.append)
    assert again == []

    def stop(line):
        raise ValueError(f"enough at step {line['step']}")

    def policies():
        return sorted(m["key"] for m in cobimo.Store(store).ls() if m["kind"] == "policy")

    before = policies()
    with pytest.raises(RuntimeError, match="enough at step 20"):
        cobimo.run(SMOKE, {"seed": 3, "learner.steps": 100}, store=store, on_metrics=stop)
    assert policies() == before, "a stopped run leaves no policy"


def test_the_store_lists_and_gets(summary, store):
    st = cobimo.Store(store)
    kinds = {m["kind"] for m in st.ls()}
    assert {"dataset", "dynamics", "cvae", "buffer", "policy"} <= kinds
    policy = st.get(summary["keys"]["policy"][:12])
    assert policy["kind"] == "policy" and os.path.isdir(policy["dir"])
    with pytest.raises(RuntimeError, match="no artifact"):
        st.get("f" * 64)


def test_tables_come_as_numpy_arrays(summary, store):
    d = cobimo.read_dataset(summary["keys"]["dataset"], store=store)
    n, od = d["meta"]["rows"], d["meta"]["obs_dim"]
    assert d["observations"].shape == (n, od) and d["observations"].dtype == np.float32
    assert d["next_observations"].shape == (n, od)
    assert d["rewards"].shape == (n,) and d["terminals"].dtype == bool
    assert d["meta"]["env"] == "pointmaze-umaze"
    b = cobimo.read_buffer(summary["keys"]["buffer"], store=store)
    assert b["meta"]["kind"] == "buffer" and b["observations"].shape[1] == od
    with pytest.raises(RuntimeError, match="missing.parquet"):
        cobimo.read_dataset("missing.parquet", store=store)


def test_a_policy_acts_as_its_onnx_export(summary, store, tmp_path):
    policy = cobimo.Policy.load(summary["keys"]["policy"], store=store)
    assert (policy.algo, policy.env) == ("cql", "pointmaze-umaze")
    obs = cobimo.read_dataset(summary["keys"]["dataset"], store=store)["observations"][:64]
    actions = policy.act(obs)
    assert actions.shape == (64, policy.act_dim)
    # One row runs through other kernel shapes than 64: the same action up to rounding.
    np.testing.assert_allclose(policy.act(obs[0]), actions[0], atol=1e-6)
    model = tmp_path / "policy.onnx"
    subprocess.run([BIN, "--store", store, "policy", "export", summary["keys"]["policy"],
                    "--onnx", str(model)], check=True, capture_output=True)
    session = onnxruntime.InferenceSession(str(model), providers=["CPUExecutionProvider"])
    (theirs,) = session.run(["action"], {"obs": obs})
    np.testing.assert_allclose(actions, theirs, atol=1e-5)


def test_a_policy_drives_gymnasiums_pendulum_to_cobimo_evals_returns(store):
    s = cobimo.run(SMOKE, {"data.collect.env": "pendulum", "data.collect.policy": "random",
                           "learner.eval_episodes": 1}, store=store)
    policy = cobimo.Policy.load(s["keys"]["policy"], store=store)
    out = subprocess.run([BIN, "--store", store, "eval", s["keys"]["policy"], "--episodes", "2",
                          "--seed", "11", "--json"], check=True, capture_output=True, text=True)
    theirs = json.loads(out.stdout)["returns"]
    env = gym.make("Pendulum-v1")
    ours = []
    for i in range(2):
        obs, _ = env.reset(seed=0)
        env.unwrapped.state = cobimo.reset_state("pendulum", 11 + i)
        obs = env.unwrapped._get_obs()
        total, done = 0.0, False
        while not done:
            obs, r, term, trunc, _ = env.step(policy.act(obs))
            total += r
            done = term or trunc
        ours.append(total)
    np.testing.assert_allclose(ours, theirs, rtol=1e-6)


def test_the_manuals_snippet_runs_as_written(tmp_path, monkeypatch):
    page = os.path.join(os.path.dirname(SMOKE), "..", "docs", "guide", "python.md")
    code = open(page).read().split("```python", 1)[1].split("```", 1)[0]
    (tmp_path / "experiments").mkdir()
    (tmp_path / "experiments" / "smoke.toml").write_text(open(SMOKE).read())
    monkeypatch.chdir(tmp_path)
    scope = {}
    exec(compile(code, "python.md", "exec"), scope)
    assert scope["actions"].shape == (64, scope["policy"].act_dim)
    assert {"dataset", "policy"} <= scope["kinds"]
