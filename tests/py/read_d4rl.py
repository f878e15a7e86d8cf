"""Reads a D4RL-layout HDF5 file with h5py as a D4RL user would and writes every dataset's
shape and dtype as JSON: {"observations": [[N, d], "float32"], "infos/qpos": ...}.

usage: read_d4rl.py FILE.hdf5 OUT.json
"""
import json
import sys

import h5py

out = {}
with h5py.File(sys.argv[1], "r") as f:
    f.visititems(lambda name, obj: out.__setitem__(name, [list(obj.shape), str(obj.dtype)])
                 if isinstance(obj, h5py.Dataset) else None)
json.dump(out, open(sys.argv[2], "w"))
