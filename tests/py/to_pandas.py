"""Rewrites a cobimo Parquet table the way a pandas user would save D4RL-style data: read
into a DataFrame, written back with `DataFrame.to_parquet` (list columns, pandas' own
metadata, none of cobimo's), and the same arrays with np.savez.

usage: to_pandas.py IN.parquet OUT.parquet OUT.npz
"""
import sys

import numpy as np
import pandas as pd

frame = pd.read_parquet(sys.argv[1])
keep = ["observations", "actions", "next_observations", "rewards", "terminals", "timeouts"]
frame = frame[keep]
frame.to_parquet(sys.argv[2])
np.savez(sys.argv[3], **{c: np.stack(frame[c]) if frame[c].dtype == object else frame[c].to_numpy()
                         for c in keep})
