"""rts with :func:`~magfilter.estimators.trajectory.trajectory_smooth`'s
``converge`` rule off and on, in one process (bound_gap.md, session 17,
s17gnmend, s17gnmend2): RMSE, coverage, what the passes said and CPU seconds
(``getrusage``) on the cells the rule may move.  Off is 5d63777's rts
(``converge=False``: the configured passes); on is the library's rule as it
stands (since s17gnmend2 the trigger: passes on only where the configured
passes ended far from their fixed point, ``trajectory.FAR_DROP_RATIO``).

Usage (from the repository root)::

    PYTHONPATH=. python benchmarks/converge_onoff.py [CELLS] [OUT]

``CELLS``: comma-separated indices of :func:`cells` (all by default);
``OUT``: a JSON-lines file the rows are appended to (default
``benchmarks/results/converge_onoff.jsonl``).  The first cell runs the rule
off twice, the first a warm-up (compiles the kernels).
"""
from __future__ import annotations

import dataclasses
import json
import resource
import sys
import warnings
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path[:0] = [str(HERE), str(HERE.parent / "tests")]

import finite_magnet  # noqa: E402
import hard_records  # noqa: E402
from conftest import small_shot  # noqa: E402

from magfilter.estimators import run_method, ukf  # noqa: E402
from magfilter.evaluate import track_errors  # noqa: E402
from magfilter.layouts import load_layout  # noqa: E402
from magfilter.scenario import load_scenario, simulate  # noqa: E402

MODE = {"converge": True}
_REAL = ukf.trajectory_smooth


def _patched(*args, **kw):
    """``trajectory_smooth`` with ``converge`` as :data:`MODE` says."""
    kw["converge"] = MODE["converge"]
    return _REAL(*args, **kw)


def cpu() -> float:
    """User + system CPU seconds of this process."""
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def _afrl():
    sc = dataclasses.replace(load_scenario("afrl_projectile"), sample_rate=25000)
    shot = simulate(sc, noise=0.001, seed=None)
    truth, _ = finite_magnet.magnetic_centre_truth(shot, sc)
    return shot, dataclasses.replace(shot, truth=truth), {"model": {"source": "multipole"}}


def cells() -> list:
    """(name, maker) pairs; a maker returns (shot, shot to score against or None, config or None)."""
    out = [("straight_yaw 0.1 % 50 kHz (test shot)",
            lambda: (small_shot("straight_yaw", noise=0.001, rate=50e3), None, None))]
    for scen, start, fault, noise in (("complex_manoeuvre", "far", "clean", 0.001),
                                      ("sand_target", "far", "clean", 0.01), ("tumbling", "far", "clean", 0.001)):
        out.append((f"{scen} {start} {fault} {noise * 100:g} % s0",
                    lambda a=(scen, start, fault, noise): (hard_records.make_shot(*a, 0), None, None)))
    out.append(("sand_poncelet ten 1 % s0",
                lambda: (simulate(load_scenario("sand_poncelet"), load_layout("ten"), noise=0.01, seed=0), None, None)))
    out.append(("afrl_projectile 25 kHz 0.1 % rts multipole", _afrl))
    for scen in ("straight_yaw", "sand_target"):
        out.append((f"{scen} far clean 0.1 % s0",
                    lambda scen=scen: (hard_records.make_shot(scen, "far", "clean", 0.001, 0), None, None)))
    return out


def main(argv: list[str]) -> None:
    """Run the cells named in ``argv[0]`` (all without), rows to ``argv[1]``."""
    warnings.simplefilter("ignore")
    ukf.trajectory_smooth = _patched
    want = argv[0].split(",") if argv else None
    path = Path(argv[1]) if len(argv) > 1 else HERE / "results" / "converge_onoff.jsonl"
    with open(path, "a") as out:
        for i, (name, make) in enumerate(cells()):
            if want and str(i) not in want:
                continue
            shot, ev, cfg = make()
            ev = ev or shot
            for j, mode in enumerate((False, False, True) if i == 0 else (False, True)):
                MODE["converge"] = mode
                c0 = cpu()
                tr = run_method(shot, "rts", cfg)
                e = track_errors(ev, tr)
                row = {"cell": name, "converge": mode, "rmse_mm": e.get("pos_rmse_mm"),
                       "cov": e.get("pos_coverage95"), "cpu_s": cpu() - c0,
                       "passes": tr.info.get("auto_smoother_passes"), "offsets": tr.info.get("auto_smoother_offsets"),
                       "tail": tr.info.get("auto_smoother_tail"), "source": tr.info.get("auto_source_model"),
                       "warmup": i == 0 and j == 0, "load": open("/proc/loadavg").read().split()[:3]}
                print(json.dumps(row, default=str), flush=True)
                out.write(json.dumps(row, default=str) + "\n")
                out.flush()


if __name__ == "__main__":
    main(sys.argv[1:])
