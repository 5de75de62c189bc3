"""Where the causal ukf loses coverage and validity on tumbling at 1 % noise
(issues #11, #12): per shot (hard_records' far / late starts, clean, seeds),
the ukf's RMSE, 95 % position coverage and valid fraction inside the array;
the first array sample and the batch start's first filtered sample; the
12-state NEES of the start, ``(x - truth) P^-1 (x - truth)`` at that sample
(chi-square(12) if honest: median 11.3, 97.5 % point 23.3), and its position
error; the coverage of the first 60 filtered samples, of the rest, and of
the fast rotation (within two logistic widths of the tilt's centre); the
noise std (hard_records' noise is a fraction of the shot's largest
peak-to-peak voltage).  Variants: the scenario as it is, and the same shot
with the tilt held at 0 deg (axis along the track) or at 90 deg (no
rotation), and the tumbling shot at the tilt-0 shot's noise std.  ``--configs``: JSON overrides run on the as-is shots.

    python benchmarks/tumbling_start.py [--seeds 3] [--starts far,late] [--noise 0.01]
        [--configs '{"ukf": {"iterations": 4}}' ...] [--start-cov-scale 1] [--fixedlag]

``--start-cov-scale K`` multiplies the accepted batch start's covariance by
K in the configs table (an experiment: the start is accepted on its own
std as before; the library has no such option).  ``--fixedlag``: the
fixedlag rows of the as-is shots, with the whole-record start's sample.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import warnings

import numpy as np
from provenance import commit as provenance_commit

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from hard_records import STARTS

VARIANTS = {"as is": None, "tilt 0": 0.0, "tilt 90": 90.0, "as is, tilt 0's noise": None}
"""The tilt each variant holds (None: the scenario's tumble); the last is the
tumbling shot with the noise std (volts) of the tilt-0 shot of the same seed."""
HEAD = 60
"""Samples after the start whose coverage is given apart."""


def shot_of(start: str, seed: int, noise: float, tilt: float | None):
    """hard_records' tumbling shot (clean), with the tilt held constant if ``tilt`` is given."""
    from magfilter.scenario import load_scenario, simulate

    sc = load_scenario("tumbling")
    kw = dict(STARTS[start])
    if tilt is not None:
        kw["tilt"] = ({"kind": "constant", "value": tilt},)
    sc = dataclasses.replace(sc, **kw)
    return simulate(sc, noise=noise, seed=sc.seed + 1000 * seed)


def figures(shot, tr, width: float) -> dict:
    """The row's figures (see the module docstring)."""
    from magfilter.evaluate import array_region, track_errors

    e = track_errors(shot, tr)
    region = array_region(shot)
    ok = region & tr.valid
    err = tr.state - shot.truth
    d2 = np.full(shot.n_samples, np.nan)
    d2[ok] = np.einsum("ni,ni->n", err[ok, :3], np.linalg.solve(tr.covariance[ok, :3, :3], err[ok, :3, None])[..., 0])
    k = int(np.flatnonzero(tr.valid)[0])
    nees = float(err[k] @ np.linalg.solve(tr.covariance[k], err[k]))
    idx = np.flatnonzero(ok)
    head, rest = idx[idx < k + HEAD], idx[idx >= k + HEAD]
    m = shot.truth[:, 6:9]
    tilt = np.arccos(np.clip(m[:, 0] / np.linalg.norm(m, axis=1), -1.0, 1.0))
    t0 = shot.time[int(np.argmax(np.abs(np.gradient(tilt, shot.time))))]   # the fastest rotation
    fast = idx[np.abs(shot.time[idx] - t0) < 2 * width] if np.ptp(tilt) > 0 else idx[:0]
    cov = lambda s: float(np.mean(d2[s] < 7.8147)) if s.size else np.nan  # noqa: E731
    return {"rmse": e["pos_rmse_mm"], "coverage": e["pos_coverage95"], "valid": e["n_valid"] / e["n_region"],
            "region0": int(np.flatnonzero(region)[0]), "start": k, "nees": nees, "err_mm": 1e3 * err[k, :3],
            "head": cov(head), "rest": cov(rest), "fast": cov(fast), "noise": float(np.median(shot.noise_std)),
            "recoveries": tr.info.get("auto_recoveries", 0)}


def scale_start(k: float) -> None:
    """Multiply every accepted batch start's covariance by ``k`` (this process only)."""
    from magfilter.estimators import trajectory

    solve = trajectory.BatchStart._solve_at

    def scaled(self, *args, **kwargs):
        got = solve(self, *args, **kwargs)
        if got is None:
            return None
        (m, x0, p0), info = got
        return (m, x0, k * p0), info

    trajectory.BatchStart._solve_at = scaled


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--starts", default="far,late")
    ap.add_argument("--noise", type=float, default=0.01)
    ap.add_argument("--configs", nargs="*", default=[])
    ap.add_argument("--start-cov-scale", type=float, default=1.0)
    ap.add_argument("--fixedlag", action="store_true")
    args = ap.parse_args()
    from magfilter.estimators import run_method
    from magfilter.scenario import load_scenario

    warnings.simplefilter("ignore")
    tilt = load_scenario("tumbling").tilt[0]
    width = float(tilt["width"])
    print(f"commit {provenance_commit()}, noise {args.noise:g}, seeds 0-{args.seeds - 1}, ukf (causal Tracker), "
          f"defaults; load {os.getloadavg()[0]:.1f}\n")
    print("| variant | start | seed | RMSE mm | coverage | valid | first array sample / start | start NEES12 | "
          "start position error mm | coverage first 60 / rest / fast rotation | noise std uV | recoveries |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for name, held in VARIANTS.items():
        for start in args.starts.split(","):
            for seed in range(args.seeds):
                noise = args.noise
                if name.endswith("tilt 0's noise"):
                    ref = shot_of(start, seed, args.noise, 0.0).noise_std
                    noise *= float(np.median(ref) / np.median(shot_of(start, seed, args.noise, None).noise_std))
                shot = shot_of(start, seed, noise, held)
                f = figures(shot, run_method(shot, "ukf", {"seed": {"workers": 1}}), width)
                print(f"| {name} | {start} | {seed} | {f['rmse']:.3g} | {f['coverage']:.2f} | {f['valid']:.2f} | "
                      f"{f['region0']} / {f['start']} | {f['nees']:.1f} | "
                      f"{', '.join(f'{v:+.1f}' for v in f['err_mm'])} | {f['head']:.2f} / {f['rest']:.2f} / "
                      f"{f['fast']:.2f} | {1e6 * f['noise']:.0f} | {f['recoveries']} |", flush=True)
    if args.fixedlag:
        print("\n| fixedlag, as is: start | seed | RMSE mm | coverage | valid | first array sample / start sample |")
        print("|---|---|---|---|---|---|")
        for start in args.starts.split(","):
            for seed in range(args.seeds):
                shot = shot_of(start, seed, args.noise, None)
                tr = run_method(shot, "fixedlag", {"seed": {"workers": 1}})
                f = figures(shot, tr, width)
                print(f"| {start} | {seed} | {f['rmse']:.3g} | {f['coverage']:.2f} | {f['valid']:.2f} | "
                      f"{f['region0']} / {tr.info.get('init_sample')} |", flush=True)
    if args.configs:
        if args.start_cov_scale != 1.0:
            scale_start(args.start_cov_scale)
        print(f"\nstart covariance x{args.start_cov_scale:g}" if args.start_cov_scale != 1.0 else "")
        print("| start | seed | " + " | ".join(args.configs) + " |")
        print("|---|---|" + "---|" * len(args.configs))
        for start in args.starts.split(","):
            for seed in range(args.seeds):
                shot = shot_of(start, seed, args.noise, None)
                cells = []
                for c in args.configs:
                    cfg = json.loads(c)
                    cfg.setdefault("seed", {})["workers"] = 1
                    f = figures(shot, run_method(shot, "ukf", cfg), width)
                    cells.append(f"{f['rmse']:.3g} / {f['coverage']:.2f} / {f['valid']:.2f}")
                print(f"| {start} | {seed} | " + " | ".join(cells) + " |", flush=True)


if __name__ == "__main__":
    main()
