"""cobimo from Python: runs, the artifact store, datasets and buffers as NumPy arrays, and
trained policies acting on NumPy batches. Every long call works in Rust with the
interpreter released; failures raise RuntimeError with cobimo's one-line message.

    import cobimo
    summary = cobimo.run("experiments/smoke.toml", {"seed": 1}, store="artifacts")
    data = cobimo.read_dataset("d.parquet")              # dict of NumPy arrays
    buffer = cobimo.read_buffer(summary["keys"]["buffer"], store="artifacts")
    policy = cobimo.Policy.load(summary["keys"]["policy"], store="artifacts")
    actions = policy.act(data["observations"][:10])    # [10, act_dim] float32
"""
import json

import numpy as np

from . import _cobimo

__version__ = _cobimo.__version__
__all__ = ["run", "Store", "read_dataset", "read_buffer", "Policy", "reset_state"]


def reset_state(env, seed):
    """The simulator state (positions, then velocities) cobimo's `env` starts from after a
    reset with `seed`: episode i of `cobimo eval --seed S` starts from seed S + i."""
    return np.asarray(_cobimo.reset_state(env, int(seed)))


def _value(v):
    """A Python value as a `--set` value (TOML): strings quoted, the rest as JSON."""
    return json.dumps(v)


def run(config, overrides=None, store="artifacts", on_metrics=None):
    """Runs a whole experiment (`cobimo run CONFIG --set k=v ...`); returns its summary
    (score, keys of every artifact, stage times) as a dict. `on_metrics`, if given, is
    called with each of the learner's metrics lines as a dict (`step`, its losses,
    `eval_score` at evaluations) while it trains; an exception it raises stops the run."""
    sets = [f"{k}={_value(v)}" for k, v in (overrides or {}).items()]
    hook = None if on_metrics is None else (lambda line: on_metrics(json.loads(line)))
    return json.loads(_cobimo.run(str(config), sets, str(store), hook))


class Store:
    """The artifact store at `path`."""

    def __init__(self, path="artifacts"):
        self.path = str(path)

    def ls(self):
        """Every artifact's manifest (kind, key, config, inputs, files, metrics, dir)."""
        return json.loads(_cobimo.store_ls(self.path))

    def get(self, key):
        """One artifact's manifest by key or unique prefix."""
        return json.loads(_cobimo.store_get(self.path, key))


def _table(source, store):
    meta, columns = _cobimo.read_table(str(source), str(store))
    meta = json.loads(meta)
    rows = meta["rows"]
    out = {}
    for name, width, floats, ints in columns:
        if floats is not None:
            a = np.frombuffer(floats, dtype="<f4")
            out[name] = a.reshape(rows, width) if width else a
        else:
            a = np.asarray(ints, dtype=np.int64)
            out[name] = a.astype(bool) if name in ("terminals", "timeouts") else a
    out["meta"] = meta
    return out


def read_dataset(path, store="artifacts"):
    """A dataset (a Parquet file or a dataset key) as a dict of NumPy arrays with D4RL's
    names (observations [N, obs_dim], actions, rewards, next_observations, terminals,
    timeouts, ...) and its facts under "meta"."""
    return _table(path, store)


def read_buffer(key, store="artifacts"):
    """A model buffer (a key in the store, or a Parquet file) like `read_dataset`."""
    return _table(key, store)


class Policy:
    """A trained policy: `Policy.load(key_or_folder, store=...)`, then `act(obs)`."""

    def __init__(self, core):
        self._core = core
        self.obs_dim, self.act_dim = core.obs_dim, core.act_dim
        self.algo, self.env, self.dir = core.algo, core.env, core.dir

    @classmethod
    def load(cls, policy, store="artifacts"):
        return cls(_cobimo.PolicyCore(str(policy), str(store)))

    def act(self, obs, stochastic=False):
        """Actions for a batch of observations ([N, obs_dim], or one [obs_dim] row):
        deterministic unless `stochastic`."""
        obs = np.ascontiguousarray(obs, dtype="<f4")
        single = obs.ndim == 1
        rows = obs.reshape(-1, self.obs_dim)
        out = np.frombuffer(self._core.act_bytes(rows.tobytes(), stochastic), dtype="<f4")
        out = out.reshape(rows.shape[0], self.act_dim)
        return out[0] if single else out
