"""rts's ``[ukf] q_dipole_select`` on the target shots outside hard_records:
sand_poncelet / sand_stop (benchmarks/mechanics.py's shots) and the finite
magnets of benchmarks/finite_magnet.py (afrl_projectile and its kin).

For each cell, rts with each SELECT in turn (``auto``, ``slowing``,
``fixed``, or ``inside``: ``slowing`` with ``ukf.slows_inside`` patched in-process
to ask also that the RTS pass has no entry crossing, i.e. its filter starts
inside the target, :func:`slows_from_inside`; or ``slowing-floorQ``: ``slowing`` with
the walk's floor ``trajectory.RTS_Q_DIPOLE_FLOOR`` patched in-process to Q,
e.g. ``slowing-floor1e9``) on the same shot: the position RMSE and 95 % coverage inside the
array (``evaluate.track_errors``; for a finite magnet against the truth at its
magnetic centre, as finite_magnet.py), the q_dipole used, and the drag law's
estimates against the truth (c0, c2, entry and exit speed, the law's depth:
error, std, whether the 95 % interval covers), with ``first x``, the
published track's first valid x (after rts's backward extension: not where
its filter started).  One line a shot and choice,
after a header with the library's commit and the load; ``--json FILE``
writes the rows, and a summary table per cell and choice ends the output.

Usage: ``python benchmarks/q_dipole_slowing.py SELECTS CELL... [--json FILE]``
with SELECTS like ``auto,slowing`` and each CELL
``scenario:layout:noise:seed[:source[:point]]`` (or hard_records' shot,
``scenario:start:faults:noise:seed`` with start ``far`` / ``late``): layout ``ten`` / ``eight``
(benchmarks/mechanics.py's layouts) or ``own`` (the scenario's own, as
finite_magnet.py), seed ``none`` for the scenario's own, source rts's
``[model] source`` (the configured one unless given), ``point`` the shot with
the magnet's size taken away (finite_magnet.py's point-dipole rows), e.g.
``python benchmarks/q_dipole_slowing.py auto,slowing sand_poncelet:ten:0.01:0
afrl_projectile:own:0.001:none:cylinder``.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))

import hard_records as hr
from finite_magnet import magnetic_centre_truth
from mechanics import truth_mechanics
from provenance import commit

from magfilter import mechanics as mech
from magfilter.estimators import run_method, smoothing, trajectory, ukf
from magfilter.evaluate import track_errors
from magfilter.layouts import load_layout
from magfilter.scenario import load_scenario, simulate


def slows_from_inside(shot, run, q_accel: float, q_dipole: float) -> bool:
    """``ukf.slows_inside`` where the RTS pass also has no entry crossing (its
    filter starts inside the target: a late start, or a 1 % far start whose
    first processed sample is already inside), the narrower trigger the
    ``inside`` choice measures."""
    if not SLOWS(shot, run, q_accel, q_dipole):
        return False
    xs = smoothing.rts_smooth(run, shot.time, q_accel, q_dipole, covariance=False)[0]
    valid = run.processed & np.all(np.isfinite(xs), axis=1)
    return mech.crossings(xs[:, 0], valid, shot.entry_x).size == 0


SLOWS, FLOOR = ukf.slows_inside, trajectory.RTS_Q_DIPOLE_FLOOR

KEYS = ("c0", "c2", "entry_speed", "exit_speed", "penetration_depth")
"""The drag law's estimates compared with the truth (``Track.mechanics``)."""


def cell_shot(cell: str):
    """``(label, shot, truth shot, mechanics truth, source)`` of one cell."""
    scen, layout, noise, seed, *rest = cell.split(":")
    if layout in hr.STARTS:
        # hard_records' shot: scenario:start:faults:noise:seed
        start, faults, noise, seed = layout, noise, seed, rest[0]
        shot = hr.make_shot(scen, start, faults, float(noise), int(seed))
        return cell, shot, shot, truth_mechanics(load_scenario(scen), shot), None
    src = rest[0] if rest else None
    point = len(rest) > 1 and rest[1] == "point"
    sc = load_scenario(scen)
    if point:
        sc = dataclasses.replace(sc, magnet=None, magnet_uniform=False)
    lay = None if layout == "own" else load_layout(layout)
    shot = simulate(sc, lay, noise=float(noise), seed=None if seed == "none" else int(seed))
    truth, _ = magnetic_centre_truth(shot, sc)
    return cell, shot, dataclasses.replace(shot, truth=truth), truth_mechanics(sc, shot), src


def mech_row(tr, truth: dict) -> dict:
    """The drag law's errors, stds and coverage against ``truth``."""
    out = {}
    m = tr.mechanics or {}
    for key in KEYS:
        if key in m and np.isfinite(m[key]) and np.isfinite(truth.get(key, np.nan)):
            err, sd = float(m[key] - truth[key]), float(m[key + "_std"])
            out.update({key + "_err": err, key + "_std": sd, key + "_cover": bool(abs(err) <= 1.96 * sd)})
    return out


def summary(rows: list[dict]) -> str:
    """Per cell group (scenario, layout, noise, source) and choice: mean RMSE
    and coverage, and the drag law's error RMS and coverage over the seeds."""
    groups: dict = {}
    for r in rows:
        groups.setdefault((r["group"], r["select"]), []).append(r)
    out = ["| cells | select | shots | pos RMSE mean (mm) | coverage mean | q_dipole (median) | "
           + " | ".join(f"{k} err RMS / cover" for k in KEYS) + " |",
           "|---|---|---|---|---|---|" + "---|" * len(KEYS)]
    for (grp, sel), g in groups.items():
        cells = []
        for k in KEYS:
            e = [r[k + "_err"] for r in g if k + "_err" in r]
            c = [r[k + "_cover"] for r in g if k + "_cover" in r]
            cells.append(f"{np.sqrt(np.mean(np.square(e))):.4g} / {sum(c)}/{len(c)}" if e else "-")
        out.append(f"| {grp} | {sel} | {len(g)} | {np.mean([r['rmse_mm'] for r in g]):.3f} | "
                   f"{np.mean([r['coverage'] for r in g]):.3f} | {np.median([r['q_dipole'] for r in g]):.3g} | "
                   + " | ".join(cells) + " |")
    return "\n".join(out)


def main() -> None:
    warnings.simplefilter("ignore")
    args = sys.argv[1:]
    out = None
    if "--json" in args:
        i = args.index("--json")
        out = Path(args[i + 1])
        args = args[:i] + args[i + 2:]
    selects = args[0].split(",")
    print(f"# benchmarks/q_dipole_slowing.py {' '.join(sys.argv[1:])}: library {commit()}, load "
          f"{os.getloadavg()[0]:.1f} at {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}", flush=True)
    rows = []
    for cell in args[1:]:
        label, shot, ev, truth, src = cell_shot(cell)
        parts = cell.split(":")
        group = ":".join(parts[:4] if parts[1] in hr.STARTS else parts[:3] + parts[4:])
        for sel in selects:
            cfg: dict = {"seed": {"workers": 1}, "ukf": {"q_dipole_select": "slowing" if sel == "inside" else sel}}
            if src:
                cfg["model"] = {"source": src}
            t0 = time.process_time()
            ukf.slows_inside = slows_from_inside if sel == "inside" else SLOWS
            if sel.startswith("slowing-floor"):
                cfg["ukf"]["q_dipole_select"] = "slowing"
                trajectory.RTS_Q_DIPOLE_FLOOR = float(sel[len("slowing-floor"):])
            try:
                tr = run_method(shot, "rts", cfg)
            finally:
                ukf.slows_inside, trajectory.RTS_Q_DIPOLE_FLOOR = SLOWS, FLOOR
            e = track_errors(ev, tr)
            first = np.flatnonzero(tr.valid)
            x0 = float(tr.state[first[0], 0]) if first.size else np.nan
            row = {"cell": label, "group": group, "select": sel, "rmse_mm": float(e["pos_rmse_mm"]),
                   "coverage": float(e["pos_coverage95"]), "q_dipole": float(tr.info["q_dipole"]),
                   "first_x": x0, "starts_inside": bool(shot.entry_x is not None and x0 > shot.entry_x),
                   "cpu_s": time.process_time() - t0, **mech_row(tr, truth),
                   "walk": {f"{q:.3g}": round(float(ll), 1) for q, ll in
                            zip(tr.info.get("q_dipole_tried", []), tr.info.get("q_dipole_log_likelihood", []))}}
            rows.append(row)
            law = " ".join(f"{k} {row[k + '_err']:+.4g}+-{row[k + '_std']:.3g}{'' if row[k + '_cover'] else '!'}"
                           for k in KEYS if k + "_err" in row)
            print(f"{label} rts {sel}: rmse {row['rmse_mm']:.3f} cov {row['coverage']:.3f} q_dipole "
                  f"{row['q_dipole']:.3g} first x {x0:+.3f} walk {row['walk'] or '-'} {law} "
                  f"{row['cpu_s']:.0f}s cpu load {os.getloadavg()[0]:.1f}", flush=True)
            if out is not None:
                out.write_text(json.dumps(rows, indent=1))
    print("\n" + summary(rows))


if __name__ == "__main__":
    main()
