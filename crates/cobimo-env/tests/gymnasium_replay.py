#!/usr/bin/env python3
"""Replays an episode in Gymnasium for tests/mujoco.rs: reads {gym_id, qpos, qvel, actions}
as JSON from argv[1], starts Gymnasium's environment from that state, applies the actions
until the episode ends, writes {obs0, obs, rewards, terminated, truncated} to argv[2]."""

import json
import sys

import gymnasium as gym
import mujoco
import numpy as np

if mujoco.__version__ != "3.17.0":
    sys.exit(f"mujoco {mujoco.__version__} is installed; the conformance test needs 3.17.0 "
             "(cargo xtask setup)")

with open(sys.argv[1]) as f:
    job = json.load(f)
env = gym.make(job["gym_id"])
env.reset(seed=0)
env.unwrapped.set_state(np.array(job["qpos"]), np.array(job["qvel"]))
out = {"obs0": env.unwrapped._get_obs().tolist(), "obs": [], "rewards": [],
       "terminated": [], "truncated": []}
for a in job["actions"]:
    obs, reward, terminated, truncated, _ = env.step(np.array(a, dtype=np.float64))
    out["obs"].append(obs.tolist())
    out["rewards"].append(float(reward))
    out["terminated"].append(bool(terminated))
    out["truncated"].append(bool(truncated))
    if terminated or truncated:
        break
with open(sys.argv[2], "w") as f:
    json.dump(out, f)
