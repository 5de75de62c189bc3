"""Filter speed on one core.

Times are CPU time of this process (``time.process_time``, best of
several runs), so that other work on a shared machine inflates them less;
the ``Tracker.step`` latencies are wall-clock (what a stream sees).

1. The compiled filter: microseconds per sample for each measurement update
   (``[ukf] update``: the iterated EKF and the plain UKF) and for filterpy's
   UKF on the same shot (24 and 30 coils), with the real-time factor (shot
   duration / compute time).
2. ``Tracker.step`` latency per sample once the streaming filter runs
   (wall median and 99th percentile; CPU mean), 30 coils at 100 kHz, beside
   the batch kernel's CPU time per sample on the same samples.
3. The whole ``track(shot, method="ukf")`` call (channel analysis and health
   check, seed, filter, track assembly) on a 7,000-sample record (30 coils,
   350 kHz), per sample (CPU and wall), and where its time goes (the
   seed's parts timed call by call; cProfile, top entries).

Usage: python benchmarks/ukf_speed.py [--quick | --no-whole | --whole-only | --step-only]   (prints markdown)

``--whole-only``: the whole run alone, best and median of five after a warm
run, as one table row headed by ``--label`` (for alternating an old tree and
a new one under the same load: ``PYTHONPATH=<old tree> python
benchmarks/ukf_speed.py --whole-only --label old``); ``--step-only``: the
compiled running step (``causal_block``) alone, in the same way.
"""

import argparse
import cProfile
import dataclasses
import io
import pstats
import re
import time
import warnings

import numpy as np
from provenance import commit as provenance_commit

from magfilter.config import load_config
from magfilter.estimators import kalman, ukf
from magfilter.estimators.seed import initial_state
from magfilter.layouts import load_layout
from magfilter.preprocess import analyse_channels
from magfilter.scenario import load_scenario, simulate

warnings.simplefilter("ignore")
UPDATES = ("iekf", "ukf")


def _filter(shot, init, ch, q, update, backend):
    return kalman.run_filter(shot, *q, init, ch, backend=backend, update=update)


def _time(shot, update, backend, init, ch, q, repeat):
    best = np.inf
    for _ in range(repeat):
        t0 = time.process_time()
        _filter(shot, init, ch, q, update, backend)
        best = min(best, time.process_time() - t0)
    return best / (shot.n_samples - init[0])


def kernel_table(cfg) -> None:
    q = (cfg.model.q_accel, cfg.model.q_dipole)
    print("| shot | coils | sample rate (kHz) | implementation | us per sample | real-time factor |")
    print("|---|---|---|---|---|---|")
    for layout, rate in (("eight", 1e5), ("ten", 1e5), ("ten", 5e4)):
        sc = dataclasses.replace(load_scenario("sand_target"), sample_rate=rate)
        shot = simulate(sc, load_layout(layout))
        ch = analyse_channels(shot)
        init = initial_state(shot, cfg)[:3]
        rows = [(u, "fast", 7) for u in UPDATES] + ([("ukf", "filterpy", 1)] if rate == 1e5 else [])
        for update, backend, rep in rows:
            _filter(shot, init, ch, q, update, backend)  # compile / warm
            per = _time(shot, update, backend, init, ch, q, rep)
            name = f"compiled, update = {update}" if backend == "fast" else "filterpy UKF"
            print(f"| sand_target | {len(shot.coils)} | {rate / 1e3:g} | {name} | {per * 1e6:.1f} | "
                  f"{(1.0 / rate) / per:.2f} |", flush=True)


def _running(shot, c) -> tuple:
    """A Tracker fed ``shot`` until it runs, and the first sample not fed."""
    tr = ukf.Tracker(shot.coils, c, noise_std=shot.noise_std)
    k = 0
    while not tr.running:
        tr.step(shot.time[k], shot.voltage[k])
        k += 1
    return tr, k


def tracker_table(cfg) -> None:
    shot = simulate(load_scenario("sand_target"))
    print("\n| Tracker.step once running, sand_target, 30 coils, 100 kHz | wall median us | wall 99th percentile us "
          "| CPU mean us | steps | `Tracker.step_block`, blocks of 64, CPU us per sample | `step_block`, all at once "
          "| batch kernel (`run_filter`, numpy whitening), same shot, CPU us per sample |")
    print("|---|---|---|---|---|---|---|---|")
    for update in UPDATES:
        c = load_config(overrides={"ukf": {"update": update}}) if len(UPDATES) > 1 else cfg
        for rep in range(2):                       # the first pass compiles
            tr = ukf.Tracker(shot.coils, c, noise_std=shot.noise_std)
            lat = []
            for k in range(shot.n_samples):
                running = tr.running
                t0 = time.perf_counter()
                tr.step(shot.time[k], shot.voltage[k])
                if running:
                    lat.append(time.perf_counter() - t0)
        # CPU time of the running steps, without per-step timers (best of three passes)
        cpu = np.inf
        for _ in range(3):
            tr, k = _running(shot, c)
            c0 = time.process_time()
            for j in range(k, shot.n_samples):
                tr.step(shot.time[j], shot.voltage[j])
            cpu = min(cpu, (time.process_time() - c0) / (shot.n_samples - k))
        # Tracker.step_block over the same running samples, in blocks of 64 (the stream's
        # blocks) and all at once (best of three passes)
        blocks = {}
        for size in (64, None):
            best = np.inf
            for _ in range(3):
                tr, k = _running(shot, c)
                step = size or shot.n_samples
                c0 = time.process_time()
                for j in range(k, shot.n_samples, step):
                    tr.step_block(shot.time[j:j + step], shot.voltage[j:j + step])
                best = min(best, (time.process_time() - c0) / (shot.n_samples - k))
            blocks[size] = best
        # the batch kernel over the same samples from the Tracker's seed
        batch = _time(shot, update, "fast", tr.init, tr._ch, (tr._qa, tr._qd), 5)
        lat = 1e6 * np.array(lat)
        print(f"| update = {update} | {np.median(lat):.1f} | {np.percentile(lat, 99):.1f} | {cpu * 1e6:.1f} | "
              f"{lat.size} | {blocks[64] * 1e6:.1f} | {blocks[None] * 1e6:.1f} | {batch * 1e6:.1f} |")


PARTS = {"analyse_channels": "channel analysis of the samples so far (each attempt)",
         "determined_at": "one-fit probe before an attempt (`seed.determined_at`)",
         "initial_state": "pointwise seed (`seed.initial_state`: stride scan, bisection, window fits)",
         "polarity_check": "polarity check on the seed window (`health.polarity_check`)",
         "grid_start": "of which: cold-fit grid searches (`fluxfit.grid_start`, 775 candidates each)",
         "run_filter": "filter over the backlog at the start (compiled)"}
"""The parts of the causal filter's start timed call by call (:func:`timed_parts`)."""


def timed_parts(run) -> tuple[list, float]:
    """Call ``run()`` with the parts of :data:`PARTS` timed call by call
    (wrapped for this measurement only); returns ``[(name, CPU s, "raised"
    or "")]`` and the total CPU time."""
    from magfilter import health
    from magfilter.estimators import fluxfit, seed

    log = []

    def wrap(mod, name):
        f = getattr(mod, name)

        def w(*a, **k):
            c0, how = time.process_time(), ""
            try:
                return f(*a, **k)
            except Exception:
                how = "raised"
                raise
            finally:
                log.append((name, time.process_time() - c0, how))
        setattr(mod, name, w)
        return f

    saved = [(ukf, n, wrap(ukf, n)) for n in ("analyse_channels", "initial_state", "run_filter")]
    saved += [(seed, n, wrap(seed, n)) for n in ("determined_at", "grid_start")]
    saved += [(health, n, wrap(health, n)) for n in ("polarity_check", "grid_start")]
    saved += [(fluxfit, "grid_start", wrap(fluxfit, "grid_start"))]
    try:
        c0 = time.process_time()
        run()
        total = time.process_time() - c0
    finally:
        for mod, n, f in saved:
            setattr(mod, n, f)
    return log, total


def start_costs(shot, cfg) -> str:
    """Where the whole causal run's CPU time goes: each call of the seed's
    parts (:func:`timed_parts`)."""
    log, total = timed_parts(lambda: ukf.track(shot, cfg))
    rows = ["| part | calls | CPU s | share |", "|---|---|---|---|"]
    for n, label in PARTS.items():
        ts = [d for name, d, _ in log if name == n]
        failed = sum(1 for name, _, how in log if name == n and how == "raised")
        extra = f" ({failed} raised: no determined start yet)" if failed else ""
        rows.append(f"| {label}{extra} | {len(ts)} | {sum(ts):.3f} | {sum(ts) / total:.0%} |")
    rows.append(f"| whole `track(method='ukf')` | 1 | {total:.3f} | 100% |")
    return "\n".join(rows)


def whole_run(cfg, profile: bool) -> None:
    sc = dataclasses.replace(load_scenario("sand_target"), sample_rate=350e3)
    shot = simulate(sc)
    print(f"\n| whole track(method='ukf'), sand_target at 350 kHz, {shot.n_samples} samples, "
          f"{len(shot.coils)} coils | CPU s | CPU us per sample | wall s |")
    print("|---|---|---|---|")
    for update in UPDATES:
        c = load_config(overrides={"ukf": {"update": update}}) if len(UPDATES) > 1 else cfg
        ukf.track(shot, c)                          # compile / warm
        best, wall = np.inf, np.inf
        for _ in range(3):
            t0, w0 = time.process_time(), time.perf_counter()
            ukf.track(shot, c)
            best = min(best, time.process_time() - t0)
            wall = min(wall, time.perf_counter() - w0)
        print(f"| update = {update} | {best:.3f} | {1e6 * best / shot.n_samples:.0f} | {wall:.3f} |")
    print("\nWhere the default run's CPU time goes (each part's calls timed):\n")
    print(start_costs(shot, cfg))
    if profile:
        pr = cProfile.Profile()
        pr.enable()
        ukf.track(shot, cfg)
        pr.disable()
        s = io.StringIO()
        pstats.Stats(pr, stream=s).sort_stats("cumulative").print_stats(18)
        lines = [re.sub(r"\S*/(site-packages|magfilter)/", r"\1/", ln) for ln in s.getvalue().splitlines() if ln.strip()]
        print("\ncProfile of the same run (cumulative, top entries; the profiler inflates Python-heavy parts):\n")
        print("```")
        print("\n".join(lines[-19:]))
        print("```")


def whole_only(cfg, label: str) -> None:
    """The whole default run on the 350 kHz record: CPU s best and median of five (after a warm run),
    as a row ``| label | best s | us per sample | median s | load |``."""
    import os

    shot = simulate(dataclasses.replace(load_scenario("sand_target"), sample_rate=350e3))
    ukf.track(shot, cfg)
    load0 = os.getloadavg()[0]
    ts = []
    for _ in range(5):
        t0 = time.process_time()
        ukf.track(shot, cfg)
        ts.append(time.process_time() - t0)
    best, med = min(ts), float(np.median(ts))
    print(f"| {label} (library {provenance_commit()}) | {best:.3f} | {1e6 * best / shot.n_samples:.0f} "
          f"| {med:.3f} | {load0:.1f}-{os.getloadavg()[0]:.1f} |")



def step_only(cfg, label: str) -> None:
    """The compiled running step alone (``ukf.causal_block`` over every
    running sample in one call, armed, from the same started Tracker's
    state each pass): CPU us per sample, best and median of ten passes
    after two warm ones, on the stream benchmark's shot (sand_target, `ten`
    layout, 1 % noise, seed 1, 100 kHz) and on the default sand_target
    shot; one table row headed by ``label`` (for alternating an old tree
    and a new one: ``PYTHONPATH=<old tree> python benchmarks/ukf_speed.py
    --step-only --label old``)."""
    import os

    cells = []
    load0 = os.getloadavg()[0]
    stream_shot = simulate(dataclasses.replace(load_scenario("sand_target"), sample_rate=1e5), load_layout("ten"),
                           noise=0.01, seed=1)
    for shot in (stream_shot, simulate(load_scenario("sand_target"))):
        tr, k = _running(shot, cfg)
        f0, i0 = tr._F.copy(), tr._I.copy()
        t, v = shot.time[k:], np.ascontiguousarray(shot.voltage[k:])
        n, c = t.size, len(shot.coils)
        out = (np.empty((n, 12)), np.empty((n, 12, 12)), np.empty((n, c), bool), np.empty(n), np.empty(n, np.int64))
        ts = []
        sens, sig2, on = tr._consider_args()     # the consider term as the Tracker runs it
        for _ in range(12):
            fb, ib, cs = f0.copy(), i0.copy(), sens.copy()
            t0 = time.process_time()
            ukf.causal_block(t, tr._t_last, v, True, fb, ib, *out, 0, cs, sig2, on)
            ts.append((time.process_time() - t0) / n)
        ts = ts[2:]
        cells.append(f"{1e6 * min(ts):.2f} | {1e6 * float(np.median(ts)):.2f}")
    print(f"| {label} (library {provenance_commit()}) | {' | '.join(cells)} | {load0:.1f}-{os.getloadavg()[0]:.1f} |")

def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="kernel table only")
    ap.add_argument("--no-whole", action="store_true", help="kernel and Tracker tables, not the whole track run")
    ap.add_argument("--whole-only", action="store_true", help="the whole run alone: best and median of five")
    ap.add_argument("--step-only", action="store_true", help="the compiled running step alone: best and median of ten")
    ap.add_argument("--label", default="", help="the --whole-only or --step-only row's first cell (the tree timed)")
    args = ap.parse_args()
    cfg = load_config()
    if args.whole_only:
        whole_only(cfg, args.label)
        return
    if args.step_only:
        step_only(cfg, args.label)
        return
    import os
    commit = provenance_commit()
    print(f"Code: commit {commit}; 1-minute load average at the start {os.getloadavg()[0]:.1f} "
          "(2 cores). Kernel, CPU-mean and whole-run figures are CPU time of the process; latencies are wall "
          "time.\n")
    kernel_table(cfg)
    if not args.quick:
        tracker_table(cfg)
    if not args.quick and not args.no_whole:
        whole_run(cfg, profile=True)
    print(f"\n1-minute load average at the end {os.getloadavg()[0]:.1f}.")


if __name__ == "__main__":
    main()
