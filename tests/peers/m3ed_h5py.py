"""Writes a tiny recording in M3ED's HDF5 layout with h5py (LZF-compressed, as M3ED ships):
<dir>/tiny_data.h5 and <dir>/tiny_depth_gt.h5.

Camera 64x48, fx = fy = 32, (cx, cy) = (31.5, 23.5). Events over 100 ms: in window w (20 ms each),
10*(w+1) events at pixel (32, 24) — ON for even k, OFF for odd — and 7 at the corner (0, 0).
Depth frames at 0, 50 and 100 ms: z = 2 + k m everywhere, 1 m in columns x < 20."""
import sys

import h5py
import numpy as np

out = sys.argv[1]
xs, ys, ts, ps = [], [], [], []
for w in range(5):
    n = 10 * (w + 1)
    for k in range(n):
        xs.append(32); ys.append(24); ts.append(w * 20000 + 100 + k * (19000 // n)); ps.append(1 if k % 2 == 0 else 0)
    for k in range(7):
        xs.append(0); ys.append(0); ts.append(w * 20000 + 500 + k * 2000); ps.append(1)
order = np.argsort(np.array(ts), kind="stable")
t = np.array(ts, dtype=np.int64)[order]
x = np.array(xs, dtype=np.uint16)[order]
y = np.array(ys, dtype=np.uint16)[order]
p = np.array(ps, dtype=np.int8)[order]
ms_map_idx = np.searchsorted(t, np.arange(0, 101) * 1000, side="left").astype(np.uint64)

with h5py.File(f"{out}/tiny_data.h5", "w") as f:
    g = f.create_group("prophesee/left")
    for name, a in [("x", x), ("y", y), ("t", t), ("p", p), ("ms_map_idx", ms_map_idx)]:
        g.create_dataset(name, data=a, compression="lzf", chunks=True)
    g.create_dataset("calib/intrinsics", data=np.array([32.0, 32.0, 31.5, 23.5]))
    g.create_dataset("calib/resolution", data=np.array([64, 48]))

depth = np.zeros((3, 48, 64), dtype=np.float32)
for k in range(3):
    depth[k] = 2.0 + k
    depth[k, :, :20] = 1.0
with h5py.File(f"{out}/tiny_depth_gt.h5", "w") as f:
    f.create_dataset("depth/prophesee/left", data=depth, compression="lzf", chunks=(1, 48, 64))
    f.create_dataset("ts", data=np.array([0, 50000, 100000], dtype=np.int64))
    f.create_dataset("ts_map_prophesee_left", data=np.searchsorted(t, [0, 50000, 100000]).astype(np.uint64))
print(len(t))
