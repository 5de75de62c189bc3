"""The ``magfilter`` command line: a thin layer over the library.

Bad input ends with one line on stderr naming the file, the field and the
problem, and exit status 2; no traceback, no output file.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import signal
import sys
import warnings
from pathlib import Path

import numpy as np

from .data import MagfilterError

log = logging.getLogger("magfilter")


def _progress(args: argparse.Namespace) -> bool:
    """Progress bars only for a person watching: not with --quiet, not when stderr is no terminal."""
    return not (args.quiet or args.log_quiet) and sys.stderr.isatty()


def _simulate(args: argparse.Namespace) -> None:
    import dataclasses

    from .io import write_shot
    from .layouts import load_layout
    from .scenario import check_record_options, load_scenario, simulate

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

    shot = read_shot(args.shot)
    track = run_method(shot, args.method, args.config, progress=_progress(args))
    write_track(track, args.out)
    ok = track.valid
    print(f"{args.out}: method {args.method}, {int(ok.sum())} of {ok.size} samples valid")


def _info(args: argparse.Namespace) -> None:
    from .io import is_track_file, read_shot, read_track
    from .report import describe_shot, describe_track

    if args.json:
        import json

        from .export import shot_summary, track_summary

        rows = [track_summary(read_track(p), p) if is_track_file(p) else shot_summary(read_shot(p), p)
                for p in args.files]
        print(json.dumps(rows if len(rows) > 1 else rows[0], indent=1, allow_nan=False))
        return
    for path in args.files:
        if is_track_file(path):
            print(describe_track(read_track(path)))
        else:
            print(describe_shot(read_shot(path)))


def _import(args: argparse.Namespace) -> None:
    from .importers import import_record
    from .io import write_shot

    if len(args.record) > 1:
        from .importers import import_scopes

        if args.format not in (None, "scope"):
            raise MagfilterError(args.record[0], "--format", "several records are oscilloscope records only")
        shot = import_scopes(args.record, args.layout, args.units, args.entry_x, args.exit_x, args.nose_sign)
        args.record = ", ".join(args.record)
    else:
        args.record = args.record[0]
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
    page = write_report(shot, tracks, args.out, interactive=args.interactive)
    print(f"{page}: report of {len(tracks)} track(s)")
    if args.interactive:
        print(f"{page.with_name('report_interactive.html')}: interactive report")


def _stream(args: argparse.Namespace) -> None:
    from .stream import Publisher, frames_from_file, frames_from_zmq, received, replay, run_stream

    sources = [x for x in (args.shot, args.stdin or None, args.subscribe) if x]
    if len(sources) != 1:
        raise MagfilterError("stream", "source", "give exactly one of SHOT, --stdin, --subscribe ADDRESS")
    if args.every < 1:
        raise MagfilterError("stream", "--every", "must be at least 1")
    config = None
    if args.config:
        from .config import load_config

        config = load_config(args.config)
    if args.shot:
        from .io import read_shot

        shot = read_shot(args.shot)
        coils, noise = shot.coils, shot.noise_std
        frames = replay(shot, args.speed)
        period = 1.0 / (shot.sample_rate * args.speed) if args.speed > 0 else None
    else:
        from .layouts import load_layout

        if not args.layout or not args.sample_rate or args.sample_rate <= 0:
            raise MagfilterError("stream", "--layout/--sample-rate", "frames need a layout and a positive sample rate")
        coils, noise = load_layout(args.layout), None
        frames = received(frames_from_file(sys.stdin.buffer, len(coils), args.sample_rate) if args.stdin
                          else frames_from_zmq(args.subscribe, len(coils), args.sample_rate))
        period = 1.0 / args.sample_rate
    pub = Publisher(args.publish, args.wait_subscriber, batch=args.batch, announce=True)
    try:
        stats = run_stream(coils, frames, pub, args.every, config, noise, period)
    finally:
        pub.close()
    print(stats.summary(), file=sys.stderr)


def _export(args: argparse.Namespace) -> None:
    from .export import write_csv, write_netcdf
    from .io import read_track

    if Path(args.out).resolve() == Path(args.track).resolve():
        raise MagfilterError(args.out, "--out", "is the input track: write the export elsewhere")
    track = read_track(args.track)
    (write_csv if args.to == "csv" else write_netcdf)(track, args.out)
    print(f"{args.out}: {track.time.size} samples of {args.track} as {args.to}")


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
    rows = run_campaign(jobs, args.workers, args.dask, progress=_progress(args))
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
    from .estimators import METHODS

    methods = tuple(s.strip() for s in args.methods.split(",") if s.strip())
    bad = [m for m in methods if m not in METHODS]
    if bad or not methods:
        raise MagfilterError("--methods", "methods", f"{','.join(bad) or 'nothing'} is not one of "
                             f"{', '.join(sorted(METHODS))}")
    run_demo(Path(args.out), progress=_progress(args), methods=methods)


def build_parser() -> argparse.ArgumentParser:
    from . import __version__
    from .demo import DEMO_METHODS
    from .estimators import METHODS

    p = _Parser(prog="magfilter", description="Track a magnetised projectile "
                                "from the voltages it induces in fixed induction coils.")
    p.add_argument("--version", action="version", version=f"magfilter {__version__}")
    p.add_argument("-q", "--quiet", dest="log_quiet", action="store_true",
                   help="errors only: no warnings, no progress bars")
    p.add_argument("-v", "--verbose", action="store_true", help="diagnostics (debug log) on stderr")
    sub = p.add_subparsers(dest="command", required=True)
    s = sub.add_parser("simulate", help="simulate a shot from a scenario TOML")
    s.add_argument("scenario", help="scenario file or built-in name")
    s.add_argument("--out", required=True, help="shot file to write (.h5)")
    s.add_argument("--layout", help="layout name (six, eight, ten, twelve) or TOML file")
    s.add_argument("--noise", type=_number(0.0), help="noise level, fraction of the largest peak-to-peak")
    s.add_argument("--seed", type=_seed, help="random seed of the noise (0 to 2**63-1)")
    s.add_argument("--start-distance", type=_number(), help="record starts this far (m) before the first coil plane")
    s.add_argument("--pretrigger", type=_nonnegative, help="samples recorded before that point (default 0)")
    s.add_argument("--offsets", type=_number(0.0), help="per-coil DC offsets, std as a fraction of the max peak-to-peak")
    s.add_argument("--gain-error", type=_number(0.0), help="per-coil relative gain error, std")
    s.add_argument("--dead", help="comma-separated coil names that read a constant")
    s.add_argument("--spikes", type=_nonnegative, help="number of one-sample spikes")
    s.add_argument("--spike-height", type=_number(0.0), help="spike height, fraction of the max peak-to-peak")
    s.add_argument("--nan-gap", type=_nonnegative, help="samples of one NaN run on one coil inside the array")
    s.set_defaults(func=_simulate)
    t = sub.add_parser("track", help="estimate the projectile's track from a shot")
    t.add_argument("shot")
    t.add_argument("--method", required=True, choices=sorted(METHODS))
    t.add_argument("--out", required=True, help="track file to write (.h5)")
    t.add_argument("--config", help="TOML config ([model] q_accel, q_dipole, ...)")
    t.add_argument("--quiet", action="store_true", help="no progress bar")
    t.set_defaults(func=_track)
    m = sub.add_parser("import", help="a digitiser record (CSV, TDMS, HDF5) or oscilloscope records to a shot file")
    m.add_argument("record", nargs="+", help="record file (.csv, .tdms, .h5), or oscilloscope records "
                   "(.trc, .isf, .wfm, .bin: several make one shot; layout records name 'stem' or 'stem:CHn')")
    m.add_argument("--layout", required=True, help="layout name or TOML file (coil geometry and record mapping)")
    m.add_argument("--out", required=True, help="shot file to write (.h5)")
    m.add_argument("--format", choices=("csv", "tdms", "h5", "scope"), help="record format (default: from the suffix)")
    m.add_argument("--units", help="voltage unit where the record does not state it (V, mV, uV)")
    m.add_argument("--time-units", help="time unit where the record does not state it (s, ms, us)")
    m.add_argument("--group", help="TDMS group to read (default: all groups)")
    m.add_argument("--voltage-dataset", help="HDF5: group of per-channel datasets or (N, K) dataset")
    m.add_argument("--time-dataset", help="HDF5: time dataset")
    m.add_argument("--sample-rate", type=_number(0.0, open_low=True),
                   help="HDF5: sampling rate, Hz, when there is no time dataset")
    m.add_argument("--entry-x", type=_number(), help="target entry plane, m")
    m.add_argument("--exit-x", type=_number(), help="target exit plane, m")
    m.add_argument("--nose-sign", type=float, default=1.0, choices=(1.0, -1.0),
                   help="+1 if the dipole points along the nose (default), -1 if against it")
    m.set_defaults(func=_import)
    i = sub.add_parser("info", help="summarise shot or track files")
    i.add_argument("files", nargs="+")
    i.add_argument("--json", action="store_true", help="one JSON object per file (a list for several) for scripts")
    i.set_defaults(func=_info)
    r = sub.add_parser("report", help="figures and an HTML page for a shot and its tracks")
    r.add_argument("shot")
    r.add_argument("tracks", nargs="+", help="track files of this shot")
    r.add_argument("--out", required=True, help="output folder (created)")
    r.add_argument("--interactive", action="store_true",
                   help="also report_interactive.html: zoomable traces with bands (self-contained, needs plotly)")
    r.set_defaults(func=_report)
    x = sub.add_parser("export", help="a track file to CSV or CF netCDF")
    x.add_argument("track")
    x.add_argument("--to", required=True, choices=("csv", "netcdf"))
    x.add_argument("--out", required=True, help="file to write")
    x.set_defaults(func=_export)
    st = sub.add_parser("stream", help="run the causal filter sample by sample, estimates as NDJSON")
    st.add_argument("shot", nargs="?", help="shot file to replay")
    st.add_argument("--stdin", action="store_true", help="read float32 frames of the layout's voltages from stdin")
    st.add_argument("--subscribe", metavar="ADDRESS", help="read float32 frames from a ZeroMQ PUB at ADDRESS")
    st.add_argument("--layout", help="layout of the frames (--stdin, --subscribe)")
    st.add_argument("--sample-rate", type=float, help="sampling rate of the frames, Hz")
    st.add_argument("--speed", type=float, default=0.0,
                    help="replay at this multiple of the recorded rate (default 0: as fast as possible)")
    st.add_argument("--every", type=int, default=1, help="publish every k-th sample (default 1)")
    st.add_argument("--publish", default="-",
                    help="'-' for stdout (default) or a ZeroMQ PUB address tcp://HOST:PORT; port 0 or * binds a "
                         "free port. The bound address is written to stderr as 'publishing on ENDPOINT' before "
                         "any wait for a subscriber")
    st.add_argument("--wait-subscriber", type=float, default=0.0, metavar="SECONDS",
                    help="wait up to this long for a subscriber before starting (ZeroMQ)")
    st.add_argument("--batch", action="store_true",
                    help="ZeroMQ: one message per block of estimates instead of one per line; the message holds "
                         "the block's NDJSON lines unchanged, each ending in a newline (the last one too): a "
                         "subscriber splits it on newlines (bytes.splitlines). No effect on stdout")
    st.add_argument("--config", help="TOML config ([model] q_accel, q_dipole, ...)")
    st.set_defaults(func=_stream)
    b = sub.add_parser("bench", help="Monte Carlo campaign: scenarios x layouts x noise x methods x seeds")
    b.add_argument("--scenarios", default="straight_yaw,complex_manoeuvre,sand_target,tumbling,process_model",
                   help="comma-separated built-in scenarios and/or process_model")
    b.add_argument("--layouts", default="default", help="comma-separated layouts; 'default' = each scenario's own")
    b.add_argument("--noise", default="0.001,0.01", help="comma-separated noise levels")
    b.add_argument("--methods", default="ukf,rts,graph,fixedlag", help="comma-separated methods")
    b.add_argument("--seeds", type=_count, default=3, help="noise seeds per combination")
    b.add_argument("--workers", type=_count, default=2, help="local processes (default 2)")
    b.add_argument("--dask", metavar="ADDRESS", help="run on the Dask scheduler at ADDRESS instead")
    b.add_argument("--out", help="markdown table to write (the rows go beside it as .json)")
    b.add_argument("--quiet", action="store_true")
    b.set_defaults(func=_bench)
    d = sub.add_parser("demo", help="simulate the default shot, track it, report")
    d.add_argument("--out", default="magfilter-demo", help="output folder (default magfilter-demo)")
    d.add_argument("--methods", default=",".join(DEMO_METHODS),
                   help=f"comma-separated methods to run (default: {','.join(DEMO_METHODS)})")
    d.add_argument("--quiet", action="store_true")
    d.set_defaults(func=_demo)
    return p


class _Parser(argparse.ArgumentParser):
    """argparse with its errors in one line (no usage block), exit 2."""

    def error(self, message: str):
        print(f"magfilter: {self.prog}: {message.splitlines()[0] if message else 'bad arguments'}",
              file=sys.stderr)
        raise SystemExit(2)


def _number(low: float | None = None, open_low: bool = False):
    """An argparse type: a finite float, at least (or above) ``low``."""
    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
        if not np.isfinite(v):
            raise argparse.ArgumentTypeError(f"{text!r} is not a finite number")
        if low is not None and (v < low or (open_low and v == low)):
            raise argparse.ArgumentTypeError(f"{text!r} must be {'above' if open_low else 'at least'} {low:g}")
        return v
    parse.__name__ = "number"
    return parse


def _seed(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if not 0 <= v < 2 ** 63:
        raise argparse.ArgumentTypeError(f"{text!r} is outside 0 to 2**63-1")
    return v


def _nonnegative(text: str) -> int:
    """An argparse type: a whole number, 0 or more."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"{text!r} must not be negative")
    return v


def _count(text: str) -> int:
    v = _seed(text)
    if v < 1:
        raise argparse.ArgumentTypeError(f"{text!r} must be at least 1")
    return v


FOLDER_OUTPUTS = {"report": "replace", "demo": "fill"}
"""Subcommands whose ``--out`` is a folder: replaced whole, or filled file by file."""


def _input_paths(args: argparse.Namespace) -> list[str]:
    """Every argument value naming an existing file (the inputs of the run)."""
    from .config import resolve

    found = []
    for key, val in vars(args).items():
        if key in ("out", "func", "command"):
            continue
        for v in (val if isinstance(val, list) else [val]):
            if isinstance(v, (str, Path)) and str(v) and Path(v).exists():
                found.append(str(v))
            elif isinstance(v, str) and key in ("scenario", "layout", "layouts", "scenarios"):
                with contextlib.suppress(MagfilterError, OSError, ValueError):   # a built-in name
                    found.append(str(resolve(v, "layouts" if key.startswith("layout") else "scenarios")))
    return found


def guard_outputs(args: argparse.Namespace) -> None:
    """Refuse the run's ``--out`` before any work (:func:`magfilter.io.check_output`):
    a non-regular file, a folder where a file is wanted, one of the inputs,
    an unwritable folder, a name too long."""
    from .io import check_output

    out = getattr(args, "out", None)
    if not out:
        return
    kind = FOLDER_OUTPUTS.get(args.command)
    inputs = _input_paths(args)
    if kind == "fill":
        dest = Path(out)
        if dest.exists() and not dest.is_dir():
            raise MagfilterError(out, "--out", "exists and is not a folder")
        if not dest.parent.is_dir() and dest.parent != dest:
            raise MagfilterError(out, "--out", f"output folder {str(dest.parent)!r} does not exist")
        return
    check_output(out, inputs, folder=kind == "replace")
    if args.command == "bench":
        check_output(Path(out).with_suffix(".json"), inputs)


LIVE_WARNINGS = {"stream"}
"""Subcommands that run open-ended: their warnings are printed as they come,
not held back until the run succeeds."""


class Terminated(KeyboardInterrupt):
    """SIGTERM or SIGHUP, raised like Ctrl-C so that every temporary is
    removed and every worker pool stopped on the way out."""


def _terminate(signum, frame):
    raise Terminated(signum)


class _Warnings:
    """Warnings of the run, held back: printed (once each) when the run
    succeeds, dropped when it fails, so bad input stays one line.  Only
    warnings meant for the user (``UserWarning`` and subclasses) are kept;
    numerical library chatter (numpy's all-NaN slices, ...) is not."""

    def __init__(self) -> None:
        self.seen: list[str] = []
        self.live = False      # long-running commands print each warning at once
        self.quiet = False     # --quiet: errors only

    def show(self, message, category, filename, lineno, file=None, line=None):
        if not issubclass(category, UserWarning):
            return
        text = " ".join(str(message).split())
        if text not in self.seen:
            self.seen.append(text)
            if self.live and not self.quiet:
                print(f"warning: {text}", file=sys.stderr)

    def flush(self) -> None:
        if not self.live and not self.quiet:
            for text in self.seen:
                print(f"warning: {text}", file=sys.stderr)
        self.seen.clear()


def _setup_logging(quiet: bool, verbose: bool) -> None:
    """One line per record on stderr: ``warning: ...`` as before, diagnostics with --verbose."""
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("%(levelname)s: %(message)s"))
    logging.addLevelName(logging.WARNING, "warning")
    logging.addLevelName(logging.INFO, "info")
    logging.addLevelName(logging.DEBUG, "debug")
    log.handlers[:] = [handler]
    log.propagate = False
    log.setLevel(logging.ERROR if quiet else logging.DEBUG if verbose else logging.WARNING)


def run() -> None:
    """The ``magfilter`` command: :func:`main`, then the exit.

    A run ended by a signal (exit 130 or 143) leaves at once, once its
    temporaries are gone and its line is printed: the interpreter's normal
    exit joins every thread and child process, and one left in an odd state
    by the signal (a pool worker forked but not yet recorded by its pool)
    would hold it for ever; the workers die with this process
    (:func:`~magfilter.estimators.common.worker_init`).
    """
    import os

    code = main()
    if code in (130, 143):
        for stream in (sys.stdout, sys.stderr):
            with contextlib.suppress(OSError, ValueError):
                stream.flush()
        os._exit(code)
    sys.exit(code)


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the exit status."""
    import logging
    import os

    held = _Warnings()
    warnings.showwarning = held.show
    logging.captureWarnings(False)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    for sig in (signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, _terminate)
    code = 0
    try:
        parser = build_parser()
        args = parser.parse_args(argv)
        if not hasattr(args, "quiet"):
            args.quiet = False
        _setup_logging(args.log_quiet, args.verbose)
        log.debug("magfilter %s: %s", args.command, " ".join(sys.argv[1:] if argv is None else argv))
        held.quiet = args.log_quiet
        held.live = args.command in LIVE_WARNINGS
        guard_outputs(args)
        with np.errstate(all="ignore"):
            args.func(args)
        sys.stdout.flush()
    except MagfilterError as e:
        held.seen.clear()
        print(f"magfilter: {' '.join(str(e).split())}", file=sys.stderr)
        return 2
    except Terminated:
        held.seen.clear()
        print("magfilter: terminated; no output written", file=sys.stderr)
        return 143
    except KeyboardInterrupt:
        held.seen.clear()
        print("magfilter: interrupted; no output written", file=sys.stderr)
        return 130
    except SystemExit as e:              # argparse: --help (0) or a one-line usage error (2)
        held.seen.clear()
        return e.code if isinstance(e.code, int) else 2
    except BrokenPipeError:
        # the reader went away (``magfilter info ... | head``): stop quietly
        with contextlib.suppress(OSError):
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, sys.stdout.fileno())
        return 141
    held.flush()
    return code


if __name__ == "__main__":
    sys.exit(main())
