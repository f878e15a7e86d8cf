"""Reads a folder's TensorBoard event files with TensorBoard's own EventAccumulator and
writes every scalar series as JSON: {tag: [[step, value], ...]}.

usage: read_tensorboard.py LOGDIR OUT.json
"""
import json
import sys

from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

acc = EventAccumulator(sys.argv[1], size_guidance={"scalars": 0})
acc.Reload()
out = {tag: [[e.step, e.value] for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}
json.dump(out, open(sys.argv[2], "w"))
