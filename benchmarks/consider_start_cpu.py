"""The CPU of ``[ukf] consider_start = "window"`` at the Tracker's start:
the window's pass (:func:`magfilter.estimators.trajectory.consider_start`,
made in ``Tracker._start`` where a consider term is in force) against
``"zero"``, in one process, alternated pairs on the same shot fed sample
by sample (the stream's loop).  Per run: the time of the step at which the
filter started (the start's burst: the batch attempt, the backlog's
filter pass and, under "window", the window's pass) and of the pass alone
(``consider_start`` timed in place), and whether the states and
covariances are those of the other rule (states: must be identical).

    python benchmarks/consider_start_cpu.py [--scenario sand_target] [--noise 0.01] [--pairs 5]
        [--consider all]
"""

from __future__ import annotations

import argparse
import dataclasses
import time
import warnings

import numpy as np
from provenance import commit as provenance_commit


def run(shot, mode: str, consider: str) -> dict:
    """One Tracker over ``shot`` under ``consider_start = mode``: the start step's time and the pass's."""
    from magfilter.config import load_config
    from magfilter.estimators import ukf

    spent = []
    orig = ukf.consider_start

    def timed(window, cfg):
        t0 = time.perf_counter()
        out = orig(window, cfg)
        spent.append(time.perf_counter() - t0)
        return out

    ukf.consider_start = timed
    try:
        cfg = load_config(overrides={"ukf": {"consider_offsets": consider, "consider_start": mode}})
        tr = ukf.Tracker(shot.coils, cfg, shot.noise_std)
        start_step, est = None, []
        for t, v in zip(shot.time, shot.voltage):
            t0 = time.perf_counter()
            out = tr.step(t, v)
            dt = time.perf_counter() - t0
            if start_step is None and tr.running:
                start_step = dt
            est.extend(out)
    finally:
        ukf.consider_start = orig
    x = np.array([e.state for e in est if e.valid])
    s = np.sqrt(np.array([np.diag(e.covariance) for e in est if e.valid]))
    return {"start_s": start_step, "pass_s": sum(spent), "calls": len(spent), "x": x, "s": s,
            "sens": tr.start_sensitivity is not None, "said": tr.start_info.get("auto_consider_start", "-"),
            "k0": tr.init[0]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="sand_target")
    ap.add_argument("--noise", type=float, default=0.01)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--pairs", type=int, default=5)
    ap.add_argument("--consider", default="all")
    args = ap.parse_args()
    from magfilter.scenario import load_scenario, simulate

    warnings.simplefilter("ignore")
    sc = load_scenario(args.scenario)
    shot = simulate(dataclasses.replace(sc), noise=args.noise, seed=args.seed)
    print(f"# consider_start_cpu.py at {provenance_commit()}: {args.scenario} {len(shot.coils)} coils "
          f"{shot.sample_rate / 1e3:g} kHz {shot.n_samples} samples, noise {args.noise:g}, seed {args.seed}, "
          f"[ukf] consider_offsets = {args.consider}; pairs alternated in one process (first pair warms up)")
    print("| pair | rule | start sample | start step ms | window pass ms (calls) | states = other rule's | "
          "position std ratio window/zero: median (at the start, max) | auto_consider_start |")
    print("|---|---|---|---|---|---|---|---|")
    rows: dict[str, list] = {"zero": [], "window": []}
    for i in range(args.pairs):
        order = ("zero", "window") if i % 2 == 0 else ("window", "zero")
        got = {m: run(shot, m, args.consider) for m in order}
        same = np.array_equal(got["zero"]["x"], got["window"]["x"], equal_nan=True)
        r = got["window"]["s"][:, :3] / got["zero"]["s"][:, :3]
        ratio = f"{float(np.nanmedian(r)):.4f} ({float(np.nanmax(r[0])):.3f} at the start, {float(np.nanmax(r)):.3f} max)"
        for m in order:
            g = got[m]
            rows[m].append(g)
            print(f"| {i} | {m} | {g['k0']} | {g['start_s'] * 1e3:.1f} | {g['pass_s'] * 1e3:.2f} ({g['calls']}) | "
                  f"{same} | {ratio} | {g['said'][:60]} |")
    for m in ("zero", "window"):
        st = [g["start_s"] * 1e3 for g in rows[m][1:]]
        ps = [g["pass_s"] * 1e3 for g in rows[m][1:]]
        print(f"# {m}: start step ms median {np.median(st):.1f} (pairs 1-{args.pairs - 1}), window pass ms median "
              f"{np.median(ps):.2f}")


if __name__ == "__main__":
    main()
