"""Writes a D4RL-layout HDF5 file with h5py and, beside it, what d4rl.qlearning_dataset
returns for it (a transcription of D4RL's loop, terminate_on_end=False), as JSON.

usage: make_d4rl.py OUT.hdf5 EXPECTED.json [--no-timeouts MAX_STEPS]
"""
import json
import sys

import h5py
import numpy as np

out, expected_path = sys.argv[1], sys.argv[2]
no_timeouts = "--no-timeouts" in sys.argv
max_steps = int(sys.argv[sys.argv.index("--no-timeouts") + 1]) if no_timeouts else None

rng = np.random.default_rng(7)
N, OBS, ACT = 40, 3, 2
observations = rng.normal(size=(N, OBS))  # float64, as in some D4RL files
actions = rng.uniform(-1, 1, size=(N, ACT)).astype(np.float32)
rewards = rng.normal(size=(N, 1))  # (N, 1): must be squeezed
terminals = np.zeros(N, dtype=bool)
timeouts = np.zeros(N, dtype=bool)
terminals[[6, 21]] = True
timeouts[[13, 30, 38]] = True
qpos = rng.normal(size=(N, 4))
qvel = rng.normal(size=(N, 4))

with h5py.File(out, "w") as f:
    f["observations"] = observations
    f["actions"] = actions
    f["rewards"] = rewards
    f["terminals"] = terminals
    if not no_timeouts:
        f["timeouts"] = timeouts
    f["infos/qpos"] = qpos
    f["infos/qvel"] = qvel


def qlearning_dataset(dataset, max_episode_steps):
    # D4RL's loop, as written in d4rl/__init__.py.
    n = dataset["rewards"].shape[0]
    obs_, next_obs_, action_, reward_, done_, rows_ = [], [], [], [], [], []
    use_timeouts = "timeouts" in dataset
    episode_step = 0
    for i in range(n - 1):
        obs = dataset["observations"][i].astype(np.float32)
        new_obs = dataset["observations"][i + 1].astype(np.float32)
        action = dataset["actions"][i].astype(np.float32)
        reward = dataset["rewards"][i].astype(np.float32)
        done_bool = bool(dataset["terminals"][i])
        if use_timeouts:
            final_timestep = dataset["timeouts"][i]
        else:
            final_timestep = episode_step == max_episode_steps - 1
        if final_timestep:
            episode_step = 0
            continue
        if done_bool or final_timestep:
            episode_step = 0
        obs_.append(obs)
        next_obs_.append(new_obs)
        action_.append(action)
        reward_.append(reward)
        done_.append(done_bool)
        rows_.append(i)
        episode_step += 1
    return dict(
        observations=np.array(obs_), actions=np.array(action_),
        next_observations=np.array(next_obs_), rewards=np.array(reward_).squeeze(),
        terminals=np.array(done_), rows=rows_,
    )


data = dict(observations=observations, actions=actions, rewards=rewards.squeeze(), terminals=terminals)
if not no_timeouts:
    data["timeouts"] = timeouts
q = qlearning_dataset(data, max_steps)
json.dump(
    dict(
        rows=len(q["rows"]),
        source_rows=q["rows"],
        observations=q["observations"].astype(np.float32).ravel().tolist(),
        next_observations=q["next_observations"].astype(np.float32).ravel().tolist(),
        actions=q["actions"].ravel().tolist(),
        rewards=q["rewards"].astype(np.float32).ravel().tolist(),
        terminals=q["terminals"].tolist(),
        qpos=qpos[q["rows"]].astype(np.float32).ravel().tolist(),
    ),
    open(expected_path, "w"),
)
