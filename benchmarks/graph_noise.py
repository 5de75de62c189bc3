"""The graph's process noise chosen by the data (issues 13 and 14).

``[graph] drag_q_select`` and ``q_dipole_select`` = "likelihood": the white
acceleration left beside the drag law and the moment's process noise are each
chosen by maximum marginal likelihood
(``magfilter.estimators.graph.select_noise``); the default since session 6 is
``drag_q_select = "likelihood"``, ``q_dipole_select = "auto"`` (the
likelihood only where the graph estimates the body's shape).  This runs the graph on the
built-in scenarios (their own noise seed, as ``ukf_accuracy.py`` does) and on
the finite-magnet shots of ``finite_magnet.py`` with the body's size not given
(``[model] source = "auto"``: the score test picks the multipole), at 0.1 % and
1 % noise, under ``default``, ``likelihood`` (q_dipole chosen on every shot)
and ``fixed`` (drag_q_accel 1e4, q_dipole 1e10, the default before), and
``drag-only`` / ``qdipole-only`` (one of the two choices each).
Position RMSE and 95 % coverage over the array region (the finite shots
against the body's magnetic centre), the values chosen, c3 against its truth
where the multipole was chosen, and the wall time (indicative under load).

``--seeds`` draws the noise with the given seeds instead (several draws a
cell); ``--sized`` keeps the finite shots' size (``auto`` then runs the exact
cylinder).

Usage::

    python benchmarks/graph_noise.py [--shots straight_yaw,afrl_projectile_long8] [--noises 0.001,0.01]
        [--configs default,drag-only] [--seeds 0,1,2] [--sized]

Prints markdown.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
import warnings

from finite_magnet import magnetic_centre_truth

from magfilter import physics as ph
from magfilter.estimators import run_method
from magfilter.evaluate import track_errors
from magfilter.scenario import load_scenario, simulate

BUILTIN = ("straight_yaw", "complex_manoeuvre", "sand_target", "tumbling")
FINITE = ("afrl_projectile", "afrl_projectile_long8", "afrl_nosed")
CONFIGS = {"default": {}, "likelihood": {"graph": {"q_dipole_select": "likelihood"}},
           "fixed": {"graph": {"drag_q_accel": 1e4, "drag_q_select": "fixed", "q_dipole_select": "fixed"}},
           "drag-only": {"graph": {"q_dipole_select": "fixed"}},
           "qdipole-only": {"graph": {"drag_q_accel": 1e4, "drag_q_select": "fixed"}}}
"""The configurations: ``drag-only`` and ``qdipole-only`` split the default's
two choices (only drag_q_accel chosen, q_dipole 1e10; only q_dipole chosen
where the shape is estimated, drag_q_accel 1e4) to tell which one moves a row."""


def row(name: str, noise: float, configs: list[str], seed: int | None = None, sized: bool = False) -> list[str]:
    sc = load_scenario(name)
    shot = simulate(sc, noise=noise, seed=seed)
    truth, zc = magnetic_centre_truth(shot, sc)
    ev = dataclasses.replace(shot, truth=truth)
    unsized = shot if sized else dataclasses.replace(shot, attrs={k: v for k, v in shot.attrs.items()
                                                                  if "magnet" not in k})
    out = []
    for label in configs:
        cfg = CONFIGS[label]
        t0 = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            tr = run_method(unsized, "graph", cfg)
        sec = time.perf_counter() - t0
        e = track_errors(ev, tr)
        src = tr.info.get("source_model", "dipole")
        c3 = "-"
        if "shape_c3" in tr.info and sc.magnet is not None:
            true3 = ph.cylinders_multipole(sc.magnet, 5, zc)[1]
            c3 = (f"{tr.info['shape_c3'] * 1e6:.5g} +- {tr.info['shape_c3_std'] * 1e6:.2g} / {true3 * 1e6:.5g} "
                  f"({100 * (tr.info['shape_c3'] / true3 - 1):+.1f} %)")
        out.append(f"| {name} | {noise:g} | {'-' if seed is None else seed} | {label} | {src} | "
                   f"{e['n_valid']}/{e['n_region']} | "
                   f"{e.get('pos_rmse_mm', float('nan')):.3f} | {e.get('pos_coverage95', float('nan')):.2f} | "
                   f"{e.get('att_rmse_deg', float('nan')):.3f} | {tr.info['q_accel']:.0e} | "
                   f"{tr.info['q_dipole']:.0e} | {c3} | {sec:.1f} |")
        print(out[-1], file=sys.stderr, flush=True)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--shots", default=",".join(BUILTIN + FINITE))
    ap.add_argument("--noises", default="0.001,0.01")
    ap.add_argument("--configs", default="default,likelihood,fixed",
                    help="comma-separated: default, likelihood (q_dipole too), fixed, drag-only, qdipole-only")
    ap.add_argument("--seeds", default="", help="comma-separated noise seeds (default: the scenario's own)")
    ap.add_argument("--sized", action="store_true", help="keep the finite shots' size (auto: the cylinder)")
    args = ap.parse_args(argv)
    seeds = [int(x) for x in args.seeds.split(",") if x.strip()] or [None]
    lines = ["| shot | noise | seed | q | source | valid in array | position RMSE (mm) | 95 % coverage | "
             "attitude RMSE (deg) | q_accel | q_dipole | c3 (mm^2) est +- std / truth | s |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for name in args.shots.split(","):
        for noise in (float(x) for x in args.noises.split(",")):
            for seed in seeds:
                lines += row(name, noise, args.configs.split(","), seed, args.sized)
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
