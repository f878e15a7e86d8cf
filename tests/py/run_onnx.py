"""Checks an ONNX model with onnx's checker and runs it in onnxruntime on the observations
of a JSON file; writes the actions as JSON.

usage: run_onnx.py MODEL.onnx OBS.json ACTIONS.json   (OBS.json: {"obs_dim": d, "obs": [...]})
"""
import json
import sys

import numpy as np
import onnx
import onnxruntime

model_path, obs_path, out_path = sys.argv[1:4]
onnx.checker.check_model(onnx.load(model_path), full_check=True)
with open(obs_path) as f:
    spec = json.load(f)
obs = np.asarray(spec["obs"], dtype=np.float32).reshape(-1, spec["obs_dim"])
session = onnxruntime.InferenceSession(model_path, providers=["CPUExecutionProvider"])
(action,) = session.run(["action"], {"obs": obs})
meta = session.get_modelmeta().custom_metadata_map
with open(out_path, "w") as f:
    json.dump({"action": action.reshape(-1).astype(float).tolist(), "metadata": meta}, f)
