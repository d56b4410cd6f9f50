# Used by `evpilot bench infer`: per-step latency of an evpilot ONNX export under onnxruntime on one
# thread (the caller pins the process to a CPU). argv: MODEL STEPS. Prints "median_ms p99_ms version".
import sys
import time

import numpy as np
import onnxruntime as ort

model, steps = sys.argv[1], int(sys.argv[2])
opts = ort.SessionOptions()
opts.intra_op_num_threads = 1
opts.inter_op_num_threads = 1
opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
sess = ort.InferenceSession(model, opts, providers=["CPUExecutionProvider"])
rng = np.random.default_rng(0)
feed = {}
for i in sess.get_inputs():
    if i.name.startswith("state"):
        feed[i.name] = np.zeros(i.shape, dtype=np.float32)
    else:
        feed[i.name] = ((rng.random(i.shape) < 0.1) * rng.integers(1, 5, i.shape)).astype(np.float32)
outputs = [o.name for o in sess.get_outputs()]
times = []
for k in range(steps + steps // 10):
    t0 = time.perf_counter_ns()
    result = sess.run(outputs, feed)
    times.append((time.perf_counter_ns() - t0) / 1e6)
    for name, value in zip(outputs, result):
        if name.startswith("state"):
            feed[name.replace("_out", "_in")] = value
times = sorted(times[steps // 10:])
print(times[len(times) // 2], times[round((len(times) - 1) * 0.99)], ort.__version__.split(".")[0] + "." + ort.__version__.split(".")[1])
