"""The graph's drag law where the first pass starts after the target (issue 13,
session 15; session 16: the law's start from the RTS chain through the backward
extension, ``trajectory.extend_backward``'s gains, instead of session 15's
``graph.track_drag_start``): afrl_projectile at a low rate, the multipole of
unknown shape on the finite body against the point dipole on the same motion
with a point magnet.

Each row: ``simulate(sc, noise, seed)`` of ``afrl_projectile`` at ``--rate``
(as tests/test_finite_magnet.py's ``_shot``), then
``run_method(shot, "graph", {"model": {"source": S}})`` and
``evaluate.track_errors``.  ``--before`` drops the extension's gains from the
drag law's chain (fea4647's path: no law where the RTS chain from the
filter's start gives none).  The "c2 (start)" column is the drag variable's
start (the RTS chain's fit), the last the graph's setup made.  ``--lever-test``
runs ``[graph] lever = "test"`` (the lever held at 0 where its Bayes factor
is below 1, session 16); ``--lever-kept`` patches ``graph._lever_choice`` out
(with ``--lever-test``: 0034a4d's path, the estimated lever always kept);
``--lever-shape`` runs ``[graph] lever = "shape"`` (the lever's prior from
the fore-aft coefficient c4, ``graph.lever_shape_prior``, session 17; the
lever column then adds the prior and c4; the default since session 17);
``--lever-estimated`` runs ``[graph] lever = "estimated"`` (the prior 0 +- 0.1
m alone, the default before).

Usage::

    python benchmarks/finite_drag_start.py [--rate 25000] [--seeds 3] [--noise 0.001] [--before] [--lever-test] [--lever-shape] [--lever-estimated] [--lever-kept] [--no-point] [--c0-bound]

Prints markdown (commit, load, command first).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
import warnings

from magfilter.estimators import graph, run_method
from magfilter.evaluate import track_errors
from magfilter.scenario import load_scenario, simulate

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from provenance import commit


def shot_of(rate: float, noise: float, seed: int, magnet: bool):
    """afrl_projectile re-simulated at ``rate``; ``magnet=False``: the same
    motion with a point dipole."""
    sc = dataclasses.replace(load_scenario("afrl_projectile"), sample_rate=rate)
    if not magnet:
        sc = dataclasses.replace(sc, magnet=None, magnet_uniform=False)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return simulate(sc, noise=noise, seed=seed)


def row(shot, source: str, before: bool, lever_kept: bool = False, lever_test: bool = False,
        lever_shape: bool = False, lever_estimated: bool = False, c0_bound: bool = False) -> dict:
    """One graph run: error, coverage, the drag law (and its start, from the
    RTS chain), c3, lever, CPU seconds."""
    starts = []
    real = graph._drag_setup

    def recording(*a, **k):
        if before:
            k["back_gain"] = None
        out = real(*a, **k)
        starts.append(out[1])
        return out

    graph._drag_setup = recording
    choice = graph._lever_choice
    if lever_kept:
        graph._lever_choice = lambda setup, current, *a, **k: (current, {"auto_lever": "kept (--lever-kept)"}, None)
    try:
        t0 = time.process_time()
        cfg = {"model": {"source": source}}
        if lever_test:
            cfg["graph"] = {"lever": "test"}
        if lever_shape:
            cfg["graph"] = {"lever": "shape"}
        if lever_estimated:
            cfg["graph"] = {"lever": "estimated"}
        if c0_bound:
            cfg.setdefault("graph", {})["drag_c0_bound"] = "hinge"
        tr = run_method(shot, "graph", cfg)
        cpu = time.process_time() - t0
    finally:
        graph._drag_setup = real
        graph._lever_choice = choice
    err = track_errors(shot, tr)
    info = tr.info
    start = next((s for s in reversed(starts) if s is not None), None)
    return {"mm": err["pos_rmse_mm"], "cov": err["pos_coverage95"],
            "drag": info.get("auto_drag_model", "-"), "c0": info.get("drag_c0"), "c2": info.get("drag_c2"),
            "c2_start": None if start is None else float(start[1]),
            "c3": info.get("shape_c3"), "c3_std": info.get("shape_c3_std"),
            "lever": info.get("lever_offset_m"), "lever_std": info.get("lever_offset_std_m"),
            "lever_free": info.get("lever_free_offset_m", info.get("lever_offset_m")),
            "lever_free_std": info.get("lever_free_offset_std_m", info.get("lever_offset_std_m")),
            "lever_said": str(info.get("auto_lever", "-")).split(" (")[0].split(":")[0].split(" under")[0],
            "prior": info.get("lever_prior_m"), "c4": info.get("shape_c4"), "c4_std": info.get("shape_c4_std"),
            "cpu": cpu, "c0_std": (tr.mechanics or {}).get("c0_std"),
            "c0_bound": info.get("auto_drag_c0_bound", "-")}


def fmt(v, spec: str, scale: float = 1.0) -> str:
    return "-" if v is None else format(float(v) * scale, spec)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rate", type=float, default=25e3)
    ap.add_argument("--seeds", type=int, nargs="+", default=[3])
    ap.add_argument("--noise", type=float, default=0.001)
    ap.add_argument("--before", action="store_true",
                    help="the drag law's chain without the backward extension's gains (fea4647's path)")
    ap.add_argument("--lever-test", action="store_true", help="[graph] lever = \"test\" (session 16)")
    ap.add_argument("--lever-shape", action="store_true",
                    help="[graph] lever = \"shape\" (the prior from c4, session 17)")
    ap.add_argument("--lever-estimated", action="store_true",
                    help="[graph] lever = \"estimated\" (the default before session 17)")
    ap.add_argument("--lever-kept", action="store_true", help="graph._lever_choice patched out (0034a4d's path)")
    ap.add_argument("--no-point", action="store_true", help="skip the point dipole's reference run")
    ap.add_argument("--c0-bound", action="store_true",
                    help="[graph] drag_c0_bound = \"hinge\" (c0 >= 0 in the solve, session 18)")
    args = ap.parse_args(argv)
    print(f"commit {commit()}, load average {os.getloadavg()[0]:.1f} at start, "
          f"`python benchmarks/finite_drag_start.py {' '.join(sys.argv[1:] if argv is None else argv)}`\n")
    print("| rate, seed | point dipole mm / cov | multipole mm / cov (x point) | drag law | c0 m/s^2, c2 (c2 start) | "
          "c3 mm^2 | lever mm (estimated; the track's) | CPU s (this process) | c0 std m/s^2; the c0 bound |")
    print("|---|---|---|---|---|---|---|---|---|")
    for seed in args.seeds:
        ref = None if args.no_point else row(shot_of(args.rate, args.noise, seed, False), "dipole", args.before)
        m = row(shot_of(args.rate, args.noise, seed, True), "multipole", args.before, args.lever_kept, args.lever_test,
                args.lever_shape, args.lever_estimated, args.c0_bound)
        shape = ("" if m["prior"] is None else f"; final {fmt(m['lever'], '.2f', 1e3)} mm, prior {m['prior'] * 1e3:.2f} mm, c4 {fmt(m['c4'], '.1f', 1e9)} +- "
                 f"{fmt(m['c4_std'], '.1f', 1e9)} mm^3")
        ratio = "" if ref is None else f" ({m['mm'] / ref['mm']:.2f}x)"
        pt = "-" if ref is None else f"{ref['mm']:.4f} / {ref['cov']:.2f}"
        print(f"| {args.rate / 1e3:g} kHz, {seed} | {pt} | {m['mm']:.4f} / {m['cov']:.2f}{ratio} | "
              f"{m['drag']} | {fmt(m['c0'], '.0f')}, {fmt(m['c2'], '.3f')} ({fmt(m['c2_start'], '.3f')}) | "
              f"{fmt(m['c3'], '.0f', 1e6)} +- {fmt(m['c3_std'], '.0f', 1e6)} | "
              f"{fmt(m['lever_free'], '.1f', 1e3)} +- {fmt(m['lever_free_std'], '.1f', 1e3)}; {m['lever_said']}{shape} | "
              f"{m['cpu'] + (0.0 if ref is None else ref['cpu']):.0f} | {fmt(m['c0_std'], '.0f')}; {m['c0_bound']} |",
              flush=True)
    print(f"\nload average {os.getloadavg()[0]:.1f} at end")


if __name__ == "__main__":
    main()
