"""Bit-identity of tracks across a behaviour-neutral change.

Tracks a few built-in shots (:data:`CASES`: hard_records.py's shots, each
with a method and a configuration) and writes each track file to a folder;
``--compare A B`` then compares two such folders, every dataset (dtype,
shape and bytes: NaN where NaN) and every attribute of every group, and
prints a markdown table.  Run once on the commit before the change and once
after, in two processes::

    python benchmarks/track_identity.py --write OUT_BEFORE     # (on the base)
    python benchmarks/track_identity.py --write OUT_AFTER      # (on the change)
    python benchmarks/track_identity.py --compare OUT_BEFORE OUT_AFTER

``--cases`` picks cases by their names (comma-separated).  The table also
says which paths each case goes through (the law's fit status, a bounded
law or drag start, a far-field refit of the start), so that a change of
those paths is shown on a track that takes them.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import warnings
from pathlib import Path

import h5py
import numpy as np
from hard_records import make_shot
from provenance import commit

CASES = {
    "sand_target-rts": ("sand_target", "far", "clean", 0.001, 0, "rts", {}),
    "straight_yaw-ukf": ("straight_yaw", "far", "clean", 0.001, 0, "ukf", {}),
    "sand_target-late-fixedlag": ("sand_target", "late", "offsets", 0.001, 0, "fixedlag", {}),
    "sand_target-late-rts": ("sand_target", "late", "offsets", 0.001, 0, "rts", {}),
    "sand_target-late-graph": ("sand_target", "late", "offsets", 0.001, 0, "graph", {}),
    "sand_target-late-all-graph": ("sand_target", "late", "all", 0.01, 0, "graph", {}),
    "tumbling-late-ukf": ("tumbling", "late", "clean", 0.001, 0, "ukf", {}),
    "tumbling-late-fixedlag-mean": ("tumbling", "late", "clean", 0.01, 1, "fixedlag", {"seed": {"far_refit": "mean"}}),
    "afrl_projectile-35k-graph": ("afrl_projectile", "35000", "clean", 0.001, 0, "graph", {}),
}
"""name: (scenario, start, faults, noise, seed, method, configuration); a
start that is a number is a sample rate instead (Hz: the scenario's own
start, re-simulated at that rate with the seed as given, as
finite_drag_start.py does).  The two graph shots of session 18 whose drag
start was the RTS law fitted again with c0, c2 >= 0 (sand_target late
offsets 0.1 % seed 0, drag_rule_probe_s18drag.md; afrl_projectile 35 kHz
0.1 % seed 0, finite_drag_start_s18drag_default_35000_0.001.md) no longer
take that path at c13ea7f (the table's "paths taken" says so); the
tumbling cases' starts are refitted about the
pre-trigger's offsets less the far field (the Tracker's ``"sample"`` rule
at 0.1 %, the opt-in ``"mean"`` rule at 1 % seed 1: tests/test_hard_records.py's
shot)."""

TIMINGS = "_seconds"
"""Attributes whose name ends so are wall times (the graph's
``optimise_seconds`` etc.): not compared (their count is given)."""


def paths_taken(f: h5py.File) -> str:
    """The paths a track went through, from its file: the law's fit status
    (bounded or not), a bounded drag start, a far-field refit."""
    said = []
    if "mechanics" in f:
        status = str(f["mechanics"].attrs.get("fit_status", ""))
        said.append("law bounded" if "at its bound" in status else f"law {status.split(' ')[0]}")
    if "at its bound" in str(f.attrs.get("auto_drag_model", "")):
        said.append("drag start bounded")
    if "time(s) more" in str(f.attrs.get("auto_init", "")):
        said.append("far-field refit")
    if "earlier accepted attempt(s) refused" in str(f.attrs.get("auto_init", "")):
        said.append("refit refused an attempt")
    return ", ".join(said) or "-"


def shot_of(scen: str, start: str, fault: str, noise: float, seed: int):
    """The case's shot (:data:`CASES`)."""
    if not start.isdigit():
        return make_shot(scen, start, fault, noise, seed)
    import dataclasses

    from magfilter.scenario import load_scenario, simulate

    return simulate(dataclasses.replace(load_scenario(scen), sample_rate=float(start)), noise=noise, seed=seed)


def write(out: Path, names: list[str]) -> None:
    """Track each case and write its file to ``out`` (``NAME.h5``)."""
    from magfilter.estimators import run_method
    from magfilter.io import write_track

    out.mkdir(parents=True, exist_ok=True)
    for name in names:
        scen, start, fault, noise, seed, method, cfg = CASES[name]
        t0 = time.process_time()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            shot = shot_of(scen, start, fault, noise, seed)
            tr = run_method(shot, method, json.loads(json.dumps(dict(cfg, seed={**cfg.get("seed", {}), "workers": 1}))))
        write_track(tr, out / f"{name}.h5")
        print(f"{name}: {time.process_time() - t0:.1f} s CPU", file=sys.stderr, flush=True)


def _items(f: h5py.File) -> dict:
    """Every dataset and every attribute of the file, by path."""
    got = {f"@/{k}": v for k, v in f.attrs.items()}

    def visit(name, obj):
        got.update({f"@{name}/{k}": v for k, v in obj.attrs.items()})
        if isinstance(obj, h5py.Dataset):
            got[name] = obj[()]

    f.visititems(visit)
    return got


def _same(a, b) -> bool:
    """Bit for bit (dtype, shape and bytes)."""
    a, b = np.asarray(a), np.asarray(b)
    if a.dtype != b.dtype or a.shape != b.shape:
        return False
    if a.dtype.kind == "O":
        return bool(np.all(a == b))
    return a.tobytes() == b.tobytes()


def compare(a: Path, b: Path, names: list[str]) -> str:
    """The markdown table of the two folders' tracks."""
    lines = ["| case | method | paths taken | datasets | attributes | result |", "|---|---|---|---:|---:|---|"]
    for name in names:
        with h5py.File(a / f"{name}.h5", "r") as fa, h5py.File(b / f"{name}.h5", "r") as fb:
            ia, ib = _items(fa), _items(fb)
            taken = paths_taken(fb)
        timed = {k for k in set(ia) | set(ib) if k.startswith("@") and k.endswith(TIMINGS)}
        diff = sorted((set(ia) ^ set(ib)) - timed) + sorted(k for k in (set(ia) & set(ib)) - timed
                                                            if not _same(ia[k], ib[k]))
        nd = sum(not k.startswith("@") for k in ia)
        result = "**bit-identical**" if not diff else "DIFFERS: " + ", ".join(diff[:8]) + (" ..." if len(diff) > 8 else "")
        lines.append(f"| {name} | {CASES[name][5]} | {taken} | {nd} | {len(ia) - nd - len(timed)} "
                     f"(+{len(timed)} timings) | {result} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--write", metavar="OUT", help="track the cases and write their files to this folder")
    p.add_argument("--compare", nargs=2, metavar=("A", "B"), help="compare two folders' track files")
    p.add_argument("--cases", default=",".join(CASES), help="comma-separated case names (default: all)")
    args = p.parse_args(argv)
    names = [n for n in args.cases.split(",") if n]
    unknown = [n for n in names if n not in CASES]
    if unknown or not (args.write or args.compare):
        print(f"error: unknown case(s) {unknown} (known: {', '.join(CASES)})" if unknown
              else "error: give --write OUT or --compare A B", file=sys.stderr)
        return 2
    if args.write:
        write(Path(args.write), names)
        print(f"wrote {len(names)} track(s) on commit {commit()}")
    if args.compare:
        print(compare(Path(args.compare[0]), Path(args.compare[1]), names))
    return 0


if __name__ == "__main__":
    sys.exit(main())
