"""Which graph drag-law starts does session 18's physical-law rule change?
(mechanics.drag_law's rule: a free fit that is not physical or accelerates
the projectile is fitted again with c0, c2 >= 0.)

For each hard_records shot (``hard_records.make_shot``) the graph is run up
to its drag-law start (``graph._drag_setup``, then stopped: no solve), and
the RTS chain's law is taken with the rule and without it
(``drag_law(physical=False)``, the law before session 18): a row where the
two statuses differ in kind (ok / bounded / refused) is one whose graph start
the rule changes (only a free fit refused as accelerating gives a different
start: a non-physical one was refitted bounded by the graph before too).

Usage::

    python benchmarks/drag_rule_probe.py [--scenarios sand_target] [--noise 0.001] [--seeds 3]

Prints markdown (commit, load, command first).
"""

from __future__ import annotations

import argparse
import os
import sys
import warnings

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from hard_records import FAULTS, STARTS, make_shot
from provenance import commit

from magfilter import mechanics as mech
from magfilter.estimators import graph, run_method


def kind(status: str) -> str:
    """ok, ok bounded or refused."""
    return status.split(" ")[0].split(":")[0] + (" bounded" if status.startswith("ok (") else "")


class _Stop(Exception):
    pass


def probe(shot) -> tuple[str, str]:
    """The RTS chain's law status with the rule and without it (the graph's start)."""
    seen = []
    law, setup = mech.drag_law, graph._drag_setup

    def watched(*a, **k):
        seen.append((law(*a, **dict(k, physical=False))[0]["fit_status"], law(*a, **k)[0]["fit_status"]))
        return law(*a, **k)

    def stop(*a, **k):
        setup(*a, **k)
        raise _Stop

    mech.drag_law, graph._drag_setup = watched, stop
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            run_method(shot, "graph", {})
    except _Stop:
        pass
    finally:
        mech.drag_law, graph._drag_setup = law, setup
    return seen[-1] if seen else ("no law", "no law")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenarios", default="sand_target")
    ap.add_argument("--noise", type=float, default=0.001)
    ap.add_argument("--seeds", type=int, default=3)
    args = ap.parse_args()
    print(f"commit {commit()}, load average {os.getloadavg()[0]:.1f} at start, "
          f"`python benchmarks/drag_rule_probe.py {' '.join(sys.argv[1:])}`\n")
    print("| scenario | start | faults | seed | free fit (before) | with the rule (after) | start changed |")
    print("|---|---|---|---|---|---|---|")
    for scen in args.scenarios.split(","):
        for start in STARTS:
            for fault in FAULTS:
                for seed in range(args.seeds):
                    before, after = probe(make_shot(scen, start, fault, args.noise, seed))
                    changed = before.startswith("refused") and after.startswith("ok")
                    print(f"| {scen} | {start} | {fault} | {seed} | {before[:90]} | {after[:120]} | "
                          f"{'yes' if changed else 'no'} ({kind(before)} -> {kind(after)}) |", flush=True)
    print(f"\nload average {os.getloadavg()[0]:.1f} at end")


if __name__ == "__main__":
    main()
