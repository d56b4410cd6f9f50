#!/usr/bin/env python3
"""How well can the teacher's actions be predicted without perception? A diagnostic for a run's dataset.

Fits small MLPs (PyTorch from the `torch` wheel that `.ci/setup` installs) to the dataset's teacher
actions from parts of the teacher observation, on the shards the offline stage trains on, and reports
the action MSE on its held-out shards (the last `--holdout-fraction`, as `evpilot offline` splits
them). The blind fits see no distance map and no events: what an event student must beat for its
perception to count. It first prints where the teacher points the camera: how often the direction
of flight lies outside the image. With `--student`, it also evaluates students' shared decoder A on the held-out
rows, fed by the approximate student F̂_S(o) and by zero features (A's blind part). With `--features`
(an offline stage's `features.safetensors`, h_S of every row), it asks what the event features add:
a blind MLP that also sees h_S, and how much of the distance map h_S predicts, per bin, per
bin angle from the direction of flight, and for trees on the path at each distance.

    python3 tools/action_floor.py runs/quick --student runs/quick/offline/student.safetensors \
        --features runs/quick/offline/features.safetensors

Every draw is seeded (`--seed`): the same command prints the same numbers on the same CPU.
"""

import argparse
import json
import math
import struct
from pathlib import Path

import numpy as np
import torch

# Teacher observation layout (`evpilot_sim::observation`).
CMD, PREV_ACTION, DISTANCE_MAP = slice(0, 3), slice(19, 23), 23
STATE = slice(3, 19)  # height, rotation matrix, world velocity, body rates: the decoder's `full` state
OBS_CLIP = 10.0  # the student's observation clip (`student_model.rs`)


def load_rows(run: Path, holdout_fraction: float):
    """(train obs, train actions, held-out obs, held-out actions) in the manifest's shard order."""
    manifest = json.loads((run / "dataset" / "manifest.json").read_text())
    files = [s["file"] for s in manifest["shards"]]
    # As `offline::split`: rounded half away from zero, at least one shard on each side.
    n_hold = min(max(1, math.floor(len(files) * holdout_fraction + 0.5)), max(1, len(files) - 1))

    def rows(names):
        parts = [np.load(run / "dataset" / f) for f in names]
        return np.concatenate([p["obs"] for p in parts]), np.concatenate([p["action"] for p in parts])

    return (*rows(files[:-n_hold]), *rows(files[-n_hold:]))


class Decoder(torch.nn.Module):
    """A's shape without features: command, previous action and state branches, fusion, two heads."""

    def __init__(self, vector=32, fusion=128, head=64):
        super().__init__()
        lin = torch.nn.Linear
        self.cmd, self.prev, self.state = lin(3, vector), lin(4, vector), lin(16, vector)
        self.fusion, self.head1, self.head2 = lin(3 * vector, fusion), lin(fusion, head), lin(head, 4)

    def forward(self, o):
        r = torch.relu
        z = torch.cat([r(self.cmd(o[:, CMD])), r(self.prev(o[:, PREV_ACTION])), r(self.state(o[:, STATE]))], 1)
        return torch.tanh(self.head2(r(self.head1(r(self.fusion(z))))))


def mlp(n_in, n_out=4, tanh=True):
    """Two hidden layers of 256; a tanh output by default (actions are in [-1, 1])."""
    lin = torch.nn.Linear
    layers = [lin(n_in, 256), torch.nn.ReLU(), lin(256, 256), torch.nn.ReLU(), lin(256, n_out)]
    return torch.nn.Sequential(*layers, *([torch.nn.Tanh()] if tanh else []))


def fit(make, x, y, xt, steps, batch, seed):
    """Builds `make()` (seeded) and trains it with Adam 1e-3, decaying as a cosine over `steps` batches
    of `batch` random rows of (`x`, `y`); returns its predictions for the held-out inputs `xt`."""
    torch.manual_seed(seed)
    net = make()
    opt = torch.optim.Adam(net.parameters(), 1e-3)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    g = torch.Generator().manual_seed(seed)
    for _ in range(steps):
        idx = torch.randint(0, len(x), (batch,), generator=g)
        loss = ((net(x[idx]) - y[idx]) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    with torch.no_grad():
        return net(xt).numpy()


def mse(pred, yt):
    """Held-out MSE per output dimension."""
    return ((pred - yt.numpy()) ** 2).mean(0)


def safetensors(path: Path):
    """The tensors of a safetensors file as numpy arrays (no `safetensors` package needed)."""
    b = path.read_bytes()
    n = struct.unpack("<Q", b[:8])[0]
    header = json.loads(b[8 : 8 + n])
    kinds = {"F32": np.float32, "F64": np.float64, "I64": np.int64}
    out = {}
    for k, v in header.items():
        if k != "__metadata__":
            s, e = v["data_offsets"]
            out[k] = np.frombuffer(b[8 + n + s : 8 + n + e], dtype=kinds[v["dtype"]]).reshape(v["shape"])
    return out


def student_mse(path: Path, obs, act):
    """(A(F̂_S(o), o), A(0, o)) action MSE of the student checkpoint at `path` (full state inputs)."""
    d = safetensors(path)
    if "decoder.state.weight" not in d or d["decoder.state.weight"].shape[1] != 16:
        raise SystemExit(f"{path}: only students with the full state inputs are supported")
    relu = lambda x: np.maximum(x, 0.0)
    lin = lambda name, x: x @ d[name + ".weight"].T.astype(np.float64) + d[name + ".bias"]
    o = np.clip((obs - d["obs_norm.mean"]) / np.sqrt(d["obs_norm.var"] + 1e-8), -OBS_CLIP, OBS_CLIP)
    h = lin("approx.l2", relu(lin("approx.l1", relu(lin("approx.l0", o)))))

    def decoder(h):
        vec = [relu(lin("decoder.command", o[:, CMD])), relu(lin("decoder.prev_action", o[:, PREV_ACTION]))]
        z = np.concatenate([h, *vec, relu(lin("decoder.state", o[:, STATE]))], 1)
        return np.tanh(lin("decoder.head2", relu(lin("decoder.head1", relu(lin("decoder.fusion", z))))))

    return ((decoder(h) - act) ** 2).mean(), ((decoder(np.zeros_like(h)) - act) ** 2).mean()


def wrap_deg(a):
    """Angles in radians to degrees in [-180, 180)."""
    return (np.degrees(a) + 180.0) % 360.0 - 180.0


def flight_angles(obs, min_speed_mps=3.0):
    """Per row: the heading's yaw from the command's, the direction of flight's from the heading's
    (degrees, counter-clockwise = left), and whether it flies faster than `min_speed_mps`."""
    r = obs[:, STATE][:, 1:10].reshape(-1, 3, 3)  # body → world, row-major: column 0 is the body x axis
    cmd = np.einsum("nij,nj->ni", r, obs[:, CMD])  # the command in the world frame
    v = obs[:, STATE][:, 10:13]
    heading = np.arctan2(r[:, 1, 0], r[:, 0, 0])
    off_cmd = wrap_deg(heading - np.arctan2(cmd[:, 1], cmd[:, 0]))
    flight = wrap_deg(np.arctan2(v[:, 1], v[:, 0]) - heading)
    return off_cmd, flight, np.hypot(v[:, 0], v[:, 1]) > min_speed_mps


def heading_report(obs, hfov_deg, min_speed_mps=3.0):
    """Prints where the teacher points its body x axis (the camera's axis) on the rows flying faster
    than `min_speed_mps`: its heading from the command, and the direction of flight from the heading,
    against the camera's half field of view. An event student cannot see where it flies when the
    teacher it imitates flies outside the image."""
    off_cmd, flight, fast = flight_angles(obs, min_speed_mps)
    off_cmd, flight = off_cmd[fast], flight[fast]
    pct = lambda a: " / ".join(f"{x:.0f}" for x in np.percentile(a, [5, 50, 95]))
    print(f"heading − command [deg], 5th / 50th / 95th percentile: {pct(off_cmd)}; direction of flight − heading: "
          f"{pct(flight)}; outside the camera's ±{hfov_deg / 2:g}°: {np.mean(np.abs(flight) > hfov_deg / 2):.0%} "
          f"of {fast.sum()} rows faster than {min_speed_mps:g} m/s")


def bin_angles_from_flight(obs_t, n_bins, bin_width_deg, min_speed_mps=3.0):
    """Each distance-map bin centre's angle from the direction of flight (degrees, left positive; bin 0
    is the leftmost, `distance_map.rs`), per row, and the mask of rows faster than `min_speed_mps`."""
    _, flight, fast = flight_angles(obs_t, min_speed_mps)
    centre = bin_width_deg * (n_bins / 2 - np.arange(n_bins) - 0.5)  # relative to the heading
    return centre[None, :] - flight[:, None], fast


def explained_by_flight_angle(sq, dmap_t, obs_t, bin_width_deg, bucket_deg=22.5):
    """Explained variance of the distance-map bins grouped by their centre's angle from the direction
    of flight, on the held-out rows flying faster than 3 m/s: tells whether a bin is hard to predict
    for where it lies in the image or for where the flight goes. `sq` holds the fit's squared errors
    per row and bin."""
    rel, fast = bin_angles_from_flight(obs_t, dmap_t.shape[1], bin_width_deg)
    bucket = np.floor(rel[fast] / bucket_deg + 0.5).astype(int)
    values, sq = dmap_t.numpy()[fast], sq[fast]
    cells = []
    for b in range(bucket.min(), bucket.max() + 1):
        m = bucket == b
        if m.sum() >= 500:  # buckets with fewer bin readings are too noisy to print
            cells.append(f"{b * bucket_deg:+.1f}°: {1 - sq[m].mean() / values[m].var():.2f} ({m.sum()})")
    return ", ".join(cells)


def near_trees(pred_m, true_m, obs_t, bin_width_deg, near_m=4.0):
    """Prints, for the bins on the path (centre within one bin width of the direction of flight) and
    those beside it (up to 45° off), what a fit predicts for trees at each true distance: its mean,
    RMSE and how often it reads nearer than `near_m`: does the student see the tree it flies at?"""
    rel, fast = bin_angles_from_flight(obs_t, true_m.shape[1], bin_width_deg)
    rel = np.abs(rel)
    print(f"| true distance (m): mean predicted, RMSE (m), share read < {near_m:g} m, bin readings | on the path | beside it |")
    print("|---|---|---|")
    edges = [0.0, 2.0, 4.0, 6.0, 8.0, float(true_m.max())]
    for lo, hi in zip(edges, edges[1:]):
        cells = []
        for where in (rel < bin_width_deg, (rel >= bin_width_deg) & (rel < 45.0)):
            m = where & fast[:, None] & (true_m >= lo) & ((true_m < hi) if hi < edges[-1] else True)
            err = pred_m[m] - true_m[m]
            cells.append(f"{pred_m[m].mean():.1f}, {np.sqrt((err ** 2).mean()):.1f}, "
                         f"{(pred_m[m] < near_m).mean():.2f}, {m.sum()}" if m.any() else "–")
        print(f"| {lo:g}–{hi:g} | {cells[0]} | {cells[1]} |", flush=True)


def feature_fits(path: Path, x, y, xt, yt, dmap, dmap_t, scale, obs_t, args):
    """Prints what the event features h_S at `path` (train rows, then held-out rows) add to the blind
    observation `x`, and how much of the distance map `dmap` (metres over `scale`, as the auxiliary
    decoder's target) they predict."""
    h = torch.tensor(safetensors(path)["h_S"], dtype=torch.float32)
    if len(h) != len(x) + len(xt):
        raise SystemExit(f"{path}: {len(h)} feature rows, the dataset has {len(x) + len(xt)}")
    mean, std = h[: len(x)].mean(0), h[: len(x)].std(0) + 1e-6
    h, ht = (h[: len(x)] - mean) / std, (h[len(x) :] - mean) / std
    blind = slice(0, DISTANCE_MAP)
    e = mse(fit(lambda: mlp(DISTANCE_MAP + h.shape[1]), torch.cat([x[:, blind], h], 1), y,
                torch.cat([xt[:, blind], ht], 1), args.steps, args.batch, args.seed), yt)
    print(f"| MLP, blind + h_S ({path}) | {e.mean():.4f} | {', '.join(f'{v:.4f}' for v in e)} |", flush=True)
    var = dmap_t.var(0).mean().item()
    for name, cols in [("h_S", None), ("blind + h_S", blind)]:
        a, at = (h, ht) if cols is None else (torch.cat([x[:, cols], h], 1), torch.cat([xt[:, cols], ht], 1))
        pred = fit(lambda: mlp(a.shape[1], dmap.shape[1], tanh=False), a, dmap, at, args.steps, args.batch, args.seed)
        sq = (pred - dmap_t.numpy()) ** 2
        e = sq.mean(0)
        per_bin = 1 - e / dmap_t.var(0).numpy()
        print(f"| scaled distance map from {name}: MSE {e.mean():.4f} "
              f"(held-out variance {var:.4f}, explained {1 - e.mean() / var:.2f}) | explained per bin, "
              f"left to right | {', '.join(f'{v:.2f}' for v in per_bin)} |", flush=True)
        print(f"| the same, per bin angle from the direction of flight (bin readings) | | "
              f"{explained_by_flight_angle(sq, dmap_t, obs_t, args.bin_width_deg)} |", flush=True)
        near_trees(pred * scale, dmap_t.numpy() * scale, obs_t, args.bin_width_deg)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run", type=Path, help="run directory with a dataset/ (e.g. runs/quick)")
    ap.add_argument("--student", type=Path, action="append", default=[], help="student.safetensors to evaluate")
    ap.add_argument("--features", type=Path, action="append", default=[], help="features.safetensors (h_S) to probe")
    ap.add_argument("--camera-hfov-deg", type=float, default=90.0, help="[sim.camera] hfov_deg")
    ap.add_argument("--bin-width-deg", type=float, default=11.25, help="[sim.sensor] bin_width_deg")
    ap.add_argument("--holdout-fraction", type=float, default=0.1, help="[offline] holdout_fraction")
    ap.add_argument("--steps", type=int, default=2000, help="batches per fit (the quick offline stage: 2000)")
    ap.add_argument("--batch", type=int, default=128, help="rows per batch (the quick offline stage: 16 × 8)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.set_num_threads(1)
    obs, act, obs_t, act_t = load_rows(args.run, args.holdout_fraction)
    print(f"{len(obs)} training rows, {len(obs_t)} held-out rows; held-out action variance {act_t.var(0).mean():.4f}")
    heading_report(obs, args.camera_hfov_deg)
    mean, std = obs.mean(0), obs.std(0) + 1e-6
    x, xt = (torch.tensor((o - mean) / std, dtype=torch.float32) for o in (obs, obs_t))
    y, yt = torch.tensor(act), torch.tensor(act_t)
    fits = [
        ("MLP, full observation (the teacher's input)", lambda: mlp(obs.shape[1]), slice(None)),
        ("MLP, no distance map (blind)", lambda: mlp(DISTANCE_MAP), slice(0, DISTANCE_MAP)),
        ("MLP, blind and no previous action", lambda: mlp(19), slice(0, 19)),
        ("A's shape, blind", Decoder, slice(None)),
    ]
    print(f"| Fit ({args.steps} × {args.batch} rows) | Held-out action MSE | thrust, roll, pitch, yaw |")
    print("|---|---|---|")
    for name, make, cols in fits:
        e = mse(fit(make, x[:, cols], y, xt[:, cols], args.steps, args.batch, args.seed), yt)
        print(f"| {name} | {e.mean():.4f} | {', '.join(f'{v:.4f}' for v in e)} |", flush=True)
    # As the auxiliary decoder's target: metres over the largest training value (`offline::max_or_one`).
    scale = max(float(obs[:, DISTANCE_MAP:].max()), 1e-6)
    dmap, dmap_t = (torch.tensor(o[:, DISTANCE_MAP:] / scale, dtype=torch.float32) for o in (obs, obs_t))
    for path in args.features:
        feature_fits(path, x, y, xt, yt, dmap, dmap_t, scale, obs_t, args)
    for path in args.student:
        approx, blind = student_mse(path, obs_t.astype(np.float64), act_t.astype(np.float64))
        print(f"| {path}: A(F̂_S(o), o) | {approx:.4f} | |")
        print(f"| {path}: A(0, o) | {blind:.4f} | |")


if __name__ == "__main__":
    main()
