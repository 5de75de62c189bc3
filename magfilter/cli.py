"""The ``magfilter`` command line: a thin layer over the library.

Bad input ends with one line on stderr naming the file, the field and the
problem, and exit status 2; no traceback, no output file.
"""

from __future__ import annotations

import argparse
import signal
import sys
import warnings
from pathlib import Path

import numpy as np

from .data import MagfilterError


def _simulate(args: argparse.Namespace) -> None:
    from .io import write_shot
    from .layouts import load_layout
    from .scenario import load_scenario, simulate

    import dataclasses

    from .scenario import check_record_options

    sc = load_scenario(args.scenario)
    opts = {k: getattr(args, k) for k in ("start_distance", "pretrigger", "offsets", "gain_error", "spikes",
                                           "spike_height", "nan_gap") if getattr(args, k) is not None}
    if args.dead is not None:
        opts["dead"] = [s.strip() for s in args.dead.split(",") if s.strip()]
    sc = dataclasses.replace(sc, **check_record_options(opts, "simulate"))
    coils = load_layout(args.layout) if args.layout else None
    shot = simulate(sc, coils, args.noise, args.seed)
    if args.layout:
        shot.attrs["layout"] = Path(args.layout).stem
    write_shot(shot, args.out)
    print(f"{args.out}: {shot.n_samples} samples x {len(shot.coils)} coils, "
          f"scenario {sc.name}, layout {shot.attrs['layout']}, noise {shot.attrs['noise']:g}")


def _track(args: argparse.Namespace) -> None:
    from .estimators import run_method
    from .io import read_shot, write_track

    if Path(args.out).resolve() == Path(args.shot).resolve():
        raise MagfilterError(args.out, "--out", "is the input shot: write the track elsewhere")
    shot = read_shot(args.shot)
    track = run_method(shot, args.method, args.config, progress=not args.quiet)
    write_track(track, args.out)
    ok = track.valid
    print(f"{args.out}: method {args.method}, {int(ok.sum())} of {ok.size} samples valid")


def _info(args: argparse.Namespace) -> None:
    from .io import is_track_file, read_shot, read_track
    from .report import describe_shot, describe_track

    for path in args.files:
        if is_track_file(path):
            print(describe_track(read_track(path)))
        else:
            print(describe_shot(read_shot(path)))


def _import(args: argparse.Namespace) -> None:
    from .importers import import_record
    from .io import write_shot

    if Path(args.out).resolve() == Path(args.record).resolve():
        raise MagfilterError(args.out, "--out", "is the input record: write the shot elsewhere")
    shot = import_record(args.record, args.layout, args.format, args.units, args.time_units, args.group,
                         args.voltage_dataset, args.time_dataset, args.sample_rate, args.entry_x, args.exit_x,
                         args.nose_sign)
    write_shot(shot, args.out)
    print(f"{args.out}: {shot.n_samples} samples x {len(shot.coils)} coils from {args.record} "
          f"(layout {shot.attrs['layout']})")


def _report(args: argparse.Namespace) -> None:
    from .io import read_shot, read_track
    from .report import write_report

    shot = read_shot(args.shot)
    tracks = [read_track(p) for p in args.tracks]
    for p, tr in zip(args.tracks, tracks):
        if tr.state.shape[0] != shot.n_samples or not np.allclose(tr.time, shot.time, rtol=0, atol=1e-12):
            raise MagfilterError(p, "time", f"is not the time axis of {args.shot}")
    page = write_report(shot, tracks, args.out)
    print(f"{page}: report of {len(tracks)} track(s)")


def _bench(args: argparse.Namespace) -> None:
    import json

    from .campaign import jobs_of, run_campaign, table
    from .estimators import METHODS

    def listed(text: str, what: str, known=None) -> list[str]:
        items = [s.strip() for s in text.split(",") if s.strip()]
        bad = [s for s in items if known is not None and s not in known]
        if not items or bad:
            raise MagfilterError(f"--{what}", what, f"{','.join(bad) or 'nothing'} is not one of {', '.join(known)}"
                                 if bad else "is empty")
        return items

    try:
        noises = [float(s) for s in listed(args.noise, "noise")]
    except ValueError:
        raise MagfilterError("--noise", "noise", f"{args.noise!r} is not a comma-separated list of numbers") from None
    layouts = [None if s == "default" else s for s in listed(args.layouts, "layouts")]
    jobs = jobs_of(listed(args.scenarios, "scenarios"), layouts, noises,
                   listed(args.methods, "methods", sorted(METHODS)), args.seeds)
    rows = run_campaign(jobs, args.workers, args.dask, progress=not args.quiet)
    text = table(rows)
    print(text)
    if args.out:
        from .io import atomic_text

        with atomic_text(args.out) as fh:
            fh.write(text + "\n")
        with atomic_text(Path(args.out).with_suffix(".json")) as fh:
            json.dump(rows, fh, indent=1, default=float)


def _demo(args: argparse.Namespace) -> None:
    from .demo import run_demo

    run_demo(Path(args.out), progress=not args.quiet)


def build_parser() -> argparse.ArgumentParser:
    from .estimators import METHODS

    p = argparse.ArgumentParser(prog="magfilter", description="Track a magnetised projectile "
                                "from the voltages it induces in fixed induction coils.")
    sub = p.add_subparsers(dest="command", required=True)
    s = sub.add_parser("simulate", help="simulate a shot from a scenario TOML")
    s.add_argument("scenario", help="scenario file or built-in name")
    s.add_argument("--out", required=True, help="shot file to write (.h5)")
    s.add_argument("--layout", help="layout name (six, eight, ten, twelve) or TOML file")
    s.add_argument("--noise", type=float, help="noise level, fraction of the largest peak-to-peak")
    s.add_argument("--seed", type=int, help="random seed of the noise")
    s.add_argument("--start-distance", type=float, help="record starts this far (m) before the first coil plane")
    s.add_argument("--pretrigger", type=int, help="samples recorded before that point (default 0)")
    s.add_argument("--offsets", type=float, help="per-coil DC offsets, std as a fraction of the max peak-to-peak")
    s.add_argument("--gain-error", type=float, help="per-coil relative gain error, std")
    s.add_argument("--dead", help="comma-separated coil names that read a constant")
    s.add_argument("--spikes", type=int, help="number of one-sample spikes")
    s.add_argument("--spike-height", type=float, help="spike height, fraction of the max peak-to-peak")
    s.add_argument("--nan-gap", type=int, help="samples of one NaN run on one coil inside the array")
    s.set_defaults(func=_simulate)
    t = sub.add_parser("track", help="estimate the projectile's track from a shot")
    t.add_argument("shot")
    t.add_argument("--method", required=True, choices=sorted(METHODS))
    t.add_argument("--out", required=True, help="track file to write (.h5)")
    t.add_argument("--config", help="TOML config ([model] q_accel, q_dipole, ...)")
    t.add_argument("--quiet", action="store_true", help="no progress bar")
    t.set_defaults(func=_track)
    m = sub.add_parser("import", help="a digitiser record (CSV, TDMS, HDF5) to a shot file")
    m.add_argument("record", help="record file (.csv, .tdms, .h5)")
    m.add_argument("--layout", required=True, help="layout name or TOML file (coil geometry and record mapping)")
    m.add_argument("--out", required=True, help="shot file to write (.h5)")
    m.add_argument("--format", choices=("csv", "tdms", "h5"), help="record format (default: from the suffix)")
    m.add_argument("--units", help="voltage unit where the record does not state it (V, mV, uV)")
    m.add_argument("--time-units", help="time unit where the record does not state it (s, ms, us)")
    m.add_argument("--group", help="TDMS group to read (default: all groups)")
    m.add_argument("--voltage-dataset", help="HDF5: group of per-channel datasets or (N, K) dataset")
    m.add_argument("--time-dataset", help="HDF5: time dataset")
    m.add_argument("--sample-rate", type=float, help="HDF5: sampling rate, Hz, when there is no time dataset")
    m.add_argument("--entry-x", type=float, help="target entry plane, m")
    m.add_argument("--exit-x", type=float, help="target exit plane, m")
    m.add_argument("--nose-sign", type=float, default=1.0, choices=(1.0, -1.0),
                   help="+1 if the dipole points along the nose (default), -1 if against it")
    m.set_defaults(func=_import)
    i = sub.add_parser("info", help="summarise shot or track files")
    i.add_argument("files", nargs="+")
    i.set_defaults(func=_info)
    r = sub.add_parser("report", help="figures and an HTML page for a shot and its tracks")
    r.add_argument("shot")
    r.add_argument("tracks", nargs="+", help="track files of this shot")
    r.add_argument("--out", required=True, help="output folder (created)")
    r.set_defaults(func=_report)
    b = sub.add_parser("bench", help="Monte Carlo campaign: scenarios x layouts x noise x methods x seeds")
    b.add_argument("--scenarios", default="straight_yaw,complex_manoeuvre,sand_target,tumbling,process_model",
                   help="comma-separated built-in scenarios and/or process_model")
    b.add_argument("--layouts", default="default", help="comma-separated layouts; 'default' = each scenario's own")
    b.add_argument("--noise", default="0.001,0.01", help="comma-separated noise levels")
    b.add_argument("--methods", default="ukf,rts,graph,fixedlag", help="comma-separated methods")
    b.add_argument("--seeds", type=int, default=3, help="noise seeds per combination")
    b.add_argument("--workers", type=int, default=2, help="local processes (default 2)")
    b.add_argument("--dask", metavar="ADDRESS", help="run on the Dask scheduler at ADDRESS instead")
    b.add_argument("--out", help="markdown table to write (the rows go beside it as .json)")
    b.add_argument("--quiet", action="store_true")
    b.set_defaults(func=_bench)
    d = sub.add_parser("demo", help="simulate the default shot, track it, report")
    d.add_argument("--out", default="magfilter-demo", help="output folder (default magfilter-demo)")
    d.add_argument("--quiet", action="store_true")
    d.set_defaults(func=_demo)
    return p


def _show_warning(message, category, filename, lineno, file=None, line=None):  # noqa: ANN001
    print(f"warning: {message}", file=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the exit status."""
    warnings.showwarning = _show_warning
    signal.signal(signal.SIGINT, signal.default_int_handler)
    parser = build_parser()
    args = parser.parse_args(argv)
    for name in ("out",):
        out = getattr(args, name, None)
        if out and args.command != "demo":
            folder = Path(out).parent
            if not folder.is_dir():
                print(f"magfilter: {out}: output folder {str(folder)!r} does not exist", file=sys.stderr)
                return 2
    try:
        with np.errstate(all="ignore"):
            args.func(args)
    except MagfilterError as e:
        print(f"magfilter: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("magfilter: interrupted; no output written", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())

