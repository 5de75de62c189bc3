"""rts's reported drag law before / after session 18's physical-law rule on
the shots where the rule bounds it (``drag_rule_probe_s18drag.md``: five
sand_target late rows).

Each shot is run once with ``rts`` (the library's default configuration);
every ``mechanics.drag_law`` call is also made with ``physical=False`` (the
free fit: the law rts reported before session 18) on the same chain, so the
before and after come from one filter run.  Printed: c0, c2 and the entry
speed with their 95 % intervals (1.96 std) against the truth (the scenario's
c0 and drag, the launch speed), and ``fit_status``.

Usage::

    python benchmarks/drag_rule_rts.py [--cells late:offsets:0.001:0,...]

A cell is ``start:faults:noise:seed`` of ``hard_records.make_shot`` on
sand_target.  Prints markdown (commit, load, command first).
"""

from __future__ import annotations

import argparse
import os
import sys
import warnings

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from hard_records import make_shot
from mechanics import truth_mechanics
from provenance import commit

from magfilter import mechanics as mech
from magfilter.estimators import run_method
from magfilter.scenario import load_scenario

CELLS = "late:offsets:0.001:0,late:offsets:0.001:1,late:all:0.001:0,late:all:0.001:1,late:all:0.01:0"
"""The five rows of ``drag_rule_probe_s18drag.md`` whose law the rule bounds."""


def laws(shot) -> tuple[dict | None, dict | None]:
    """rts's law without the rule and with it (the track's own: the last call)."""
    seen = []
    law = mech.drag_law

    def watched(*a, **k):
        free, ruled = law(*a, **dict(k, physical=False)), law(*a, **k)
        seen.append((free and free[0], ruled and ruled[0]))
        return ruled

    mech.drag_law = watched
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            tr = run_method(shot, "rts", {}, progress=False)
    finally:
        mech.drag_law = law
    if not seen or tr.mechanics is None:
        return None, None
    return seen[-1]


def cell(value: float, std: float, truth: float, fmt: str) -> str:
    """``value +- 1.96 std (truth in / OUT)``."""
    half = 1.96 * std
    inside = abs(value - truth) <= half
    return f"{value:{fmt}} +- {half:{fmt}} ({'in' if inside else 'OUT'})"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cells", default=CELLS)
    args = ap.parse_args()
    print(f"commit {commit()}, load average {os.getloadavg()[0]:.1f} at start, "
          f"`python benchmarks/drag_rule_rts.py {' '.join(sys.argv[1:])}`\n")
    sc = load_scenario("sand_target")
    print("| cell | law | c0 +- 95 % (truth in?) | c2 +- 95 % | entry speed +- 95 % | fit_status |")
    print("|---|---|---|---|---|---|")
    for c in args.cells.split(","):
        start, fault, noise, seed = c.split(":")
        shot = make_shot("sand_target", start, fault, float(noise), int(seed))
        truth = truth_mechanics(sc, shot)
        label = f"{start} {fault} {100 * float(noise):g} % s{seed}"
        pair = laws(shot)
        if pair[0] is None:
            print(f"| {label} | - | no law | | | |", flush=True)
            continue
        for name, m in zip(("free (before)", "rule (after)"), pair):
            print(f"| {label} | {name} | {cell(m['c0'], m['c0_std'], truth['c0'], '.4g')} | "
                  f"{cell(m['c2'], m['c2_std'], truth['c2'], '.4f')} | "
                  f"{cell(m['entry_speed'], m['entry_speed_std'], truth['entry_speed'], '.1f')} | "
                  f"{m['fit_status'][:110]} |", flush=True)
    print(f"\ntruth: c0 = {sc.c0:g}, c2 = {sc.drag:g}, entry speed = {truth['entry_speed']:.1f} m/s; "
          f"load average {os.getloadavg()[0]:.1f} at end")


if __name__ == "__main__":
    main()
