"""Loads a Minari dataset with the real minari package and writes what it reads, as JSON.

usage: load_minari.py ROOT DATASET_ID OUT.json   (ROOT is MINARI_DATASETS_PATH)
"""
import json
import os
import sys
import warnings

root, dataset_id, out = sys.argv[1:4]
os.environ["MINARI_DATASETS_PATH"] = root
warnings.filterwarnings("ignore")

import minari  # noqa: E402
import numpy as np  # noqa: E402

ds = minari.load_dataset(dataset_id)
episodes = [dict(steps=len(e.actions), obs_rows=int(np.asarray(e.observations).shape[0]),
                 terminated=bool(np.asarray(e.terminations)[-1]),
                 reward=float(np.sum(e.rewards)))
            for e in ds.iterate_episodes()]
json.dump(dict(total_steps=int(ds.total_steps), total_episodes=int(ds.total_episodes),
               action_space=str(ds.action_space), episodes=episodes), open(out, "w"))
