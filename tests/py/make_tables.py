"""Writes one set of D4RL-layout arrays the ways other tools write them, for the tabular
importers' tests: a D4RL HDF5 file (h5py), a raw Parquet table from pandas (list columns,
float64 observations, no cobimo metadata), the same arrays with np.savez_compressed, and a
qlearning_dataset-style table (next_observations, 0/1 float terminals, fixed-size lists)
from pyarrow with its values as JSON. Then the hostile variants: ragged lists, a flag of 2, a null, a missing
column.

usage: make_tables.py OUT_DIR
"""
import json
import os
import sys

import h5py
import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

out = sys.argv[1]
rng = np.random.default_rng(11)
N, OBS, ACT = 40, 3, 2
observations = rng.normal(size=(N, OBS))  # float64
actions = rng.uniform(-1, 1, size=(N, ACT)).astype(np.float32)
rewards = rng.normal(size=N)
terminals = np.zeros(N, dtype=bool)
timeouts = np.zeros(N, dtype=bool)
terminals[[6, 21]] = True
timeouts[[13, 30, 38]] = True
qpos = rng.normal(size=(N, 4))

with h5py.File(os.path.join(out, "raw.hdf5"), "w") as f:
    f["observations"] = observations
    f["actions"] = actions
    f["rewards"] = rewards
    f["terminals"] = terminals
    f["timeouts"] = timeouts
    f["infos/qpos"] = qpos

frame = pd.DataFrame({
    "observations": list(observations),
    "actions": list(actions),
    "rewards": rewards,
    "terminals": terminals,
    "timeouts": timeouts,
    "infos/qpos": list(qpos),
})
frame.to_parquet(os.path.join(out, "raw.parquet"))

np.savez_compressed(os.path.join(out, "raw.npz"), observations=observations, actions=actions,
                    rewards=rewards, terminals=terminals, timeouts=timeouts,
                    **{"infos/qpos": qpos})

# qlearning_dataset's output layout: every row a transition.
# Each row's successor is the next row's observation but after a terminal (rows 6, 21) and
# at the end, where it is a state of its own.
next_observations = np.concatenate([observations[1:], rng.normal(size=(1, OBS))]).astype(np.float32)
next_observations[[6, 21]] = rng.normal(size=(2, OBS))


def fixed(rows):
    rows = np.asarray(rows, dtype=np.float32)
    return pa.FixedSizeListArray.from_arrays(pa.array(rows.reshape(-1)), rows.shape[1])


pq.write_table(pa.table({
    "observations": fixed(observations),
    "actions": fixed(actions),
    "next_observations": fixed(next_observations),
    "rewards": pa.array(rewards.astype(np.float32)),
    "terminals": pa.array(terminals.astype(np.float32)),
}), os.path.join(out, "qlearning.parquet"))
with open(os.path.join(out, "qlearning.json"), "w") as f:
    json.dump({"observations": observations.astype(np.float32).reshape(-1).tolist(),
               "next_observations": next_observations.reshape(-1).tolist(),
               "terminals": terminals.tolist()}, f)

# Hostile tables: each differs from raw.parquet in one way.
ragged = frame.copy()
ragged.at[17, "observations"] = np.zeros(OBS + 1)
ragged.to_parquet(os.path.join(out, "ragged.parquet"))
bad_flag = frame.copy()
bad_flag["terminals"] = bad_flag["terminals"].astype(np.int64)
bad_flag.at[9, "terminals"] = 2
bad_flag.to_parquet(os.path.join(out, "bad_flag.parquet"))
null = frame.copy()
null["rewards"] = null["rewards"].astype(object)
null.at[3, "rewards"] = None
null.to_parquet(os.path.join(out, "null.parquet"))
frame.drop(columns=["actions"]).to_parquet(os.path.join(out, "no_actions.parquet"))
