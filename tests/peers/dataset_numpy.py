"""Reads an evpilot dataset shard with numpy (the independent reader) and prints, per member,
its name, dtype, shape and the sum of its values."""
import sys

import numpy as np

shard = np.load(sys.argv[1])
for name in sorted(shard.files):
    a = shard[name]
    print(name, a.dtype.str, ",".join(str(d) for d in a.shape), repr(float(a.astype(np.float64).sum())))
