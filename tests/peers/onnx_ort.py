"""Runs an evpilot ONNX export with onnxruntime (the real peer), step by step.

Usage: onnx_ort.py MODEL.onnx < episodes.json
stdin: {"episodes": [[{"input0": [...], "input1": [...]}, ...], ...]}, every input flattened in the
model's declared layout; the recurrent states start at zero in each episode and are fed back.
stdout: one JSON list per step, the model's `output` values. The model is checked with onnx.checker
first.
"""
import json
import sys

import numpy as np
import onnx
import onnxruntime as ort

model_path = sys.argv[1]
onnx.checker.check_model(onnx.load(model_path), full_check=True)
opts = ort.SessionOptions()
opts.intra_op_num_threads = 1
sess = ort.InferenceSession(model_path, opts, providers=["CPUExecutionProvider"])
inputs = {i.name: i.shape for i in sess.get_inputs()}
states = [n for n in inputs if n.startswith("state")]
outputs = [o.name for o in sess.get_outputs()]
for episode in json.load(sys.stdin)["episodes"]:
    state = {n: np.zeros(inputs[n], dtype=np.float32) for n in states}
    for step in episode:
        feed = dict(state)
        for name, values in step.items():
            feed[name] = np.asarray(values, dtype=np.float32).reshape(inputs[name])
        result = dict(zip(outputs, sess.run(outputs, feed)))
        for n in states:
            state[n] = result[n.replace("_in", "_out")]
        print(json.dumps(result["output"].reshape(-1).tolist()))
