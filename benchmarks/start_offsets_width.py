"""Candidate widths for the causal batch start's estimated offsets (session 12, branch s12width).

On late records without a pre-trigger, with DC offsets (``hard_records.py``'s shots), the
:class:`~magfilter.estimators.ukf.Tracker` is run until its batch start is accepted; the start's
offsets are then compared with the true ones, in units of several widths:

- ``fit``: the fit's std (Gauss-Newton, scaled by the reduced chi-square where above one);
- ``x3``: ``START_OFFSETS_INFLATION`` times it (what the filter carries);
- ``grow L``: the fit's std and the offsets' change since the consistent fit of the window ``L``
  samples shorter, in quadrature;
- ``zero ray``: the fit's std and the extent along the ray to zero offsets, ``|u| / sqrt(dC)``
  (dC: the zero-offsets fit's cost less the accepted fit's), in quadrature;
- ``profile L``: the fit's std and the 1-sigma extent along the ``grow L`` direction, from the
  profile cost (trajectory solved again with the offsets fixed) at the step to the shorter fit;
- ``boot``: the fit's std and the mean change of 3 refits of records simulated from the estimate
  (trajectory, offsets, white noise), in quadrature (a parametric bootstrap of the bias).

Printed: the rms over the coils of (estimate - truth) / width, "z rms"; a width that measures the
error gives about 1 on every shot.  Also ``d truth``: the profile cost of the true offsets less
the estimate's.  Diagnostics only (library functions are wrapped to see the start's solves).

Usage: ``python benchmarks/start_offsets_width.py [--shots complex_manoeuvre:0,...]``
"""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from hard_records import make_shot

from magfilter.data import Shot
from magfilter.estimators import kalman, trajectory, ukf

SHOTS = ",".join(f"{s}:{k}" for s in ("complex_manoeuvre", "straight_yaw", "sand_target") for k in range(3))


def start_solves(scen: str, seed: int) -> tuple | None:
    """The Tracker on the shot until its batch start: (shot, start info, the offset solves
    (record, channels, lo, args, kwargs, trajectory, offsets), the costs (n, offsets?, cost))."""
    solves, costs, flag = [], [], [False]
    smooth, cost = trajectory.trajectory_smooth, trajectory.trajectory_cost

    def wsmooth(ps, pch, xs, lo, *a, **k):
        flag[0] = bool(k.get("offsets"))
        r = smooth(ps, pch, xs, lo, *a, **k)
        flag[0] = bool(k.get("offsets"))
        if flag[0] and r[2] is not None:
            solves.append((ps, pch, lo, a, k, r[0], r[2].info["smoother_offset_V"].copy()))
        return r

    def wcost(ps, *a):
        c = cost(ps, *a)
        costs.append((ps.n_samples, flag[0], c))
        return c

    trajectory.trajectory_smooth, trajectory.trajectory_cost = wsmooth, wcost
    ukf.trajectory_smooth = trajectory.trajectory_smooth
    try:
        shot = make_shot(scen, "late", "offsets", 0.001, seed)
        tr = ukf.Tracker(shot.coils, ukf.as_config({"seed": {"workers": 1}}), shot.noise_std)
        for a in range(0, shot.n_samples, 32):
            tr.step_block(shot.time[a:a + 32], shot.voltage[a:a + 32])
            if tr.start_info.get("init_source") == "batch":
                break
    finally:
        trajectory.trajectory_smooth, trajectory.trajectory_cost = smooth, cost
        ukf.trajectory_smooth = trajectory.trajectory_smooth
    if "init_offsets_V" not in tr.start_info:
        return None
    return shot, tr.start_info, solves, costs


def widths(scen: str, seed: int) -> dict | None:
    """The z rms of the start's offsets under each candidate width (module docstring) on one
    shot, or None when the start kept zero offsets."""
    got = start_solves(scen, seed)
    if got is None:
        return None
    shot, info, solves, costs = got
    acc = info["init_offsets_V"]
    sd = info["init_offsets_std_V"] / trajectory.START_OFFSETS_INFLATION
    err = acc - shot.attrs["fault_offsets_V"]
    end = info["init_sample"]
    ps, pch, lo, args, kw, xacc, _ = [s for s in solves if s[0].n_samples == end and np.allclose(s[6], acc)][-1]
    qa, qd, cfg, source, passes = args[:5]

    def z(w: np.ndarray) -> float:
        return float(np.sqrt(np.mean((err / w) ** 2)))

    def profile(o: np.ndarray) -> float:
        p2 = Shot(ps.time, ps.voltage - o[None], ps.coils, noise_std=ps.noise_std, source=ps.source)
        x = trajectory.trajectory_smooth(p2, pch, xacc, lo, qa, qd, cfg, source, passes)[0]
        zz, mask = kalman.whiten(p2, pch)
        strong = np.zeros(ps.n_samples, bool)
        strong[lo:] = np.max(np.abs(trajectory._whitened_voltages(p2, pch, x[lo:], source)), axis=1) >= trajectory.WEAK
        return trajectory.trajectory_cost(p2, pch, x, lo, qa, qd, source, (zz, mask & strong[:, None]))

    row = {"shot": f"{scen}:{seed}", "start": end, "fit": z(sd), "x3": z(trajectory.START_OFFSETS_INFLATION * sd)}
    c0 = profile(acc)
    row["d truth"] = profile(shot.attrs["fault_offsets_V"]) - c0
    for L in (16, 32, 48):
        prev = [s[6] for s in solves if s[0].n_samples == end - L]
        if prev:
            u = min(prev, key=lambda o: np.sum(((o - acc) / sd) ** 2)) - acc
            row[f"grow {L}"] = z(np.hypot(sd, u))
            d = profile(acc + u) - c0
            row[f"profile {L}"] = z(np.hypot(sd, np.abs(u) / np.sqrt(max(d, 1e-9))))
    # the zero-offsets fits at this attempt come before its first offsets solve
    first = next(i for i, c in enumerate(costs) if c[0] == end and c[1])
    zero = min(c[2] for c in costs[:first] if c[0] == end and not c[1])
    row["zero ray"] = z(np.hypot(sd, np.abs(acc) / np.sqrt(max(zero - c0, 1e-9))))
    h = trajectory._whitened_voltages(ps, pch, xacc[lo:], source) * pch.noise[None]
    rng = np.random.default_rng(7)
    bias = []
    for _ in range(3):
        v = ps.voltage.copy()
        v[lo:] = h + acc[None] + pch.noise[None] * rng.standard_normal(h.shape)
        p2 = Shot(ps.time, v, ps.coils, noise_std=ps.noise_std, source=ps.source)
        bias.append(trajectory.trajectory_smooth(p2, pch, xacc, lo, *args, **kw)[2].info["smoother_offset_V"] - acc)
    row["boot"] = z(np.hypot(sd, np.mean(bias, axis=0)))
    return row


def main() -> None:
    """Print the table (markdown) over ``--shots``."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--shots", default=SHOTS, help="scenario:seed,... (hard_records.py's seeds)")
    a = ap.parse_args()
    cols = ["start", "d truth", "fit", "x3", "grow 16", "grow 32", "grow 48", "profile 16", "profile 32",
            "profile 48", "zero ray", "boot"]
    print("| shot (late offsets 0.1 %) | " + " | ".join(cols) + " |")
    print("|---" * (len(cols) + 1) + "|")
    for s in a.shots.split(","):
        scen, seed = s.split(":")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            r = widths(scen, int(seed))
        if r is None:
            print(f"| {s} | the start kept zero offsets |")
            continue
        cells = [f"{r[c]:.3g}" if c in r else "-" for c in cols]
        print(f"| {r['shot']} | " + " | ".join(cells) + " |", flush=True)


if __name__ == "__main__":
    main()
