"""``magfilter demo``: the main job on the built-in default shot.

Simulates the sand-target scenario, tracks it with the baselines, the UKF,
the RTS smoother and the factor graph, writes the shot, the tracks, a
summary table against the truth and the shot report (``report/report.html``)
to a folder.
"""

from __future__ import annotations

import time
import warnings
from pathlib import Path

import numpy as np

from .data import MagfilterError, Shot, Track
from .estimators import run_method
from .evaluate import track_errors
from .io import atomic_text, write_shot, write_track
from .plots import plot_tracks, plot_voltages
from .report import describe_shot, describe_track, write_report
from .scenario import load_scenario, simulate

DEFAULT_SCENARIO = "sand_target"
DEMO_METHODS = ("pointwise", "polynomial", "ukf", "rts", "graph")
REPORT_METHODS = ("pointwise", "ukf", "rts", "graph")


def summary_table(shot: Shot, tracks: dict[str, tuple[Track, float]]) -> str:
    """Markdown table: position and attitude RMSE inside the array, time per sample."""
    rows = ["| method | valid in array | position RMSE (mm) | attitude RMSE (deg) | "
            "wall time per sample, with seeding (ms) |", "|---|---|---|---|---|"]
    for name, (tr, sec) in tracks.items():
        e = track_errors(shot, tr)
        rows.append(f"| {name} | {e['n_valid']}/{e['n_region']} | {e.get('pos_rmse_mm', np.nan):.3f} | "
                    f"{e.get('att_rmse_deg', np.nan):.3f} | {1e3 * sec / shot.n_samples:.3f} |")
    return "\n".join(rows)


def run_demo(out: Path, progress: bool = True, methods: tuple[str, ...] = DEMO_METHODS) -> None:
    """Simulate, track with each method, write files and figures to ``out``.

    Parameters
    ----------
    out : Path
        Output folder (created).
    progress : bool
    methods : tuple of str
        The methods to run (default :data:`DEMO_METHODS`); the report shows
        those of :data:`REPORT_METHODS` among them.
    """
    if out.exists() and not out.is_dir():
        raise MagfilterError(str(out), "", "exists and is not a folder")
    out.mkdir(parents=True, exist_ok=True)
    shot = simulate(load_scenario(DEFAULT_SCENARIO))
    shot.source = "shot.h5"
    write_shot(shot, out / "shot.h5")
    print(describe_shot(shot))
    plot_voltages(shot, out / "voltages.png")
    tracks: dict[str, tuple[Track, float]] = {}
    for m in methods:
        t0 = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            tr = run_method(shot, m, progress=progress)
        tracks[m] = (tr, time.perf_counter() - t0)
        write_track(tr, out / f"track_{m}.h5")
        print(describe_track(tr))
    plot_tracks(shot, [t for t, _ in tracks.values()], out / "tracks.png")
    table = summary_table(shot, tracks)
    with atomic_text(out / "summary.md") as fh:
        fh.write(table + "\n")
    page = write_report(shot, [tracks[m][0] for m in REPORT_METHODS if m in tracks] or
                        [t for t, _ in tracks.values()], out / "report")
    print("\n" + table)
    print(f"\nwrote {out}/: shot.h5, track_*.h5, voltages.png, tracks.png, summary.md")
    print(f"open {page} for the shot report (entry/exit attitude with 95 % intervals, figures)")
