"""Makes a Minari dataset with the real minari package (create_dataset_from_buffers, which
needs no jax) and writes what minari itself reads back from it, as JSON.

usage: make_minari.py ROOT EXPECTED.json   (ROOT becomes MINARI_DATASETS_PATH)
"""
import json
import os
import sys
import warnings

root, expected_path = sys.argv[1], sys.argv[2]
os.environ["MINARI_DATASETS_PATH"] = root
warnings.filterwarnings("ignore")

import gymnasium as gym  # noqa: E402
import minari  # noqa: E402
import numpy as np  # noqa: E402
from minari.data_collector.episode_buffer import EpisodeBuffer  # noqa: E402

env = gym.make("Pendulum-v1", max_episode_steps=12)
env.action_space.seed(3)
buffers = []
lengths = [12, 5, 12, 9]  # 5 and 9: cut short and flagged as terminations by hand
for ep, length in enumerate(lengths):
    o, _ = env.reset(seed=ep)
    obs, acts, rews, terms, truncs = [o], [], [], [], []
    for t in range(length):
        a = env.action_space.sample()
        o, r, term, trunc, _ = env.step(a)
        if t == length - 1 and length < 12:
            term = True
        obs.append(o)
        acts.append(a)
        rews.append(r)
        terms.append(term)
        truncs.append(trunc)
    buffers.append(EpisodeBuffer(id=ep, seed=ep, observations=np.array(obs), actions=np.array(acts),
                                 rewards=rews, terminations=terms, truncations=truncs, infos={}))

# An unbounded observation space puts Python's Infinity into metadata.json.
space = gym.spaces.Box(-np.inf, np.inf, shape=(3,), dtype=np.float32)
minari.create_dataset_from_buffers(
    dataset_id="pendulum/cobimo-test-v0", buffer=buffers, env=env, algorithm_name="random",
    observation_space=space, ref_min_score=-1500.0, ref_max_score=-100.0,
)

ds = minari.load_dataset("pendulum/cobimo-test-v0")
episodes = []
for e in ds.iterate_episodes():
    episodes.append(dict(
        id=int(e.id),
        observations=np.asarray(e.observations, dtype=np.float32).ravel().tolist(),
        actions=np.asarray(e.actions, dtype=np.float32).ravel().tolist(),
        rewards=np.asarray(e.rewards, dtype=np.float32).ravel().tolist(),
        terminations=np.asarray(e.terminations).tolist(),
        truncations=np.asarray(e.truncations).tolist(),
    ))
json.dump(dict(path=os.path.join(root, "pendulum", "cobimo-test-v0"), episodes=episodes,
               total_steps=int(ds.total_steps)), open(expected_path, "w"))
