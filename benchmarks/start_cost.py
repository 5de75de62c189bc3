"""Where the Tracker's causal start costs CPU in ``magfilter stream``: the
stream.py shot (sand_target, ``ten`` layout, 30 coils, 1 % noise, seed 1,
100 kHz, 2,000 samples) fed to a :class:`~magfilter.estimators.ukf.Tracker`
block by block (``step_block``, blocks of 64, as ``stream.replay`` at speed
0 hands them), with explicit CPU timers (``time.process_time``) wrapped
around the parts of the start: each try (``Tracker._try_start``), the channel
analysis, each ``BatchStart.attempt`` with its solves (``_solve_at``), the
trajectory smoother's runs and Gauss-Newton passes, the line guesses, the
far-field refits, the pointwise seed's parts, the ``consider_start`` window
pass, the polarity check, and the backlog's filter run (``_start``).  The
wrappers only time and count: the library's code and defaults are unchanged
(the wrappers are put in place here, in this process, and nothing else).

The feed is made twice in one process (a fresh Tracker each time): the
first run includes the first-call compilation (numba kernels loaded or
compiled, scipy and module imports), the second is the steady cost.  Then,
where cheap, a few what-ifs on the same shot, each a config override of a
fresh Tracker, run after the steady pass (not defaults; only to size what a
change could save).

Usage: python benchmarks/start_cost.py [--out benchmarks/results/start_cost.txt] [--whatif] [--voltages]
"""

from __future__ import annotations

import argparse
import os
import time
from collections import defaultdict

import numpy as np
from provenance import commit as provenance_commit
from stream import shot_at

T: dict = defaultdict(float)        # part -> CPU s
N: dict = defaultdict(int)          # part -> calls
TRIES: list = []                    # tries: (samples held, cpu, of it the channel analysis, attempts, started)
LOG: list = []                      # attempts: (end sample, solves, passes, guesses, window, accepted, cpu)


def timed(owner, name: str, part: str, hook=None):
    """Wrap ``owner.name`` so that its CPU and calls add to ``T[part]``, ``N[part]``."""
    fn = getattr(owner, name)

    def wrapper(*a, **k):
        c0 = time.process_time()
        try:
            out = fn(*a, **k)
        finally:
            T[part] += time.process_time() - c0
            N[part] += 1
        if hook is not None:
            hook(a, k, out, time.process_time() - c0)
        return out

    setattr(owner, name, wrapper)


def instrument() -> None:
    from magfilter import health
    from magfilter import preprocess as pre
    from magfilter.estimators import fluxfit, seed, trajectory, ukf

    # the attempt's own log: the window, the solves and passes it made
    state = {}

    def before_attempt(fn):
        def wrapper(self, shot, ch, end, first=None):
            s0, p0, g0, r0 = self.solves, N["passes (rts_smooth in trajectory_smooth)"], self.guesses.fits, \
                N["far-field refit"]
            a0 = self.attempts
            c0 = time.process_time()
            out = fn(self, shot, ch, end, first)
            dc = time.process_time() - c0
            T["BatchStart.attempt"] += dc
            N["BatchStart.attempt"] += 1
            if self.attempts > a0:
                sc = self.cfg.seed
                lo = max(int(ch.trigger) if first is None else int(first), 0, end + 1 - int(sc.start_window))
                LOG.append((state.get("base", 0) + end, self.solves - s0,
                            N["passes (rts_smooth in trajectory_smooth)"] - p0, self.guesses.fits - g0,
                            end - lo + 1, out is not None, N["far-field refit"] - r0, dc))
            return out
        return wrapper

    trajectory.BatchStart.attempt = before_attempt(trajectory.BatchStart.attempt)
    for owner, name, part in (
        (trajectory.BatchStart, "_solve_at", "BatchStart._solve_at"),
        (trajectory.BatchStart, "_far_field_refit", "far-field refit"),
        (trajectory, "trajectory_smooth", "trajectory_smooth (the solves)"),
        (trajectory, "rts_smooth", "passes (rts_smooth in trajectory_smooth)"),
        (trajectory, "run_filter", "run_filter in trajectory_smooth"),
        (trajectory, "trajectory_cost", "trajectory_cost"),
        (trajectory, "window_gains", "window_gains (accepted)"),
        (seed.LineGuesses, "__call__", "line guesses (generator build)"),
        (seed.LineGuesses, "_fit", "line guesses: pointwise fits"),
        (fluxfit, "flux_problem", "flux_problem"),
        (fluxfit, "grown_box", "grown_box"),
        (fluxfit, "determined_samples", "determined_samples (pointwise check)"),
        (ukf, "analyse_channels", "analyse_channels (channel analysis)"),
        (ukf, "initial_state", "initial_state (pointwise seed)"),
        (ukf, "consider_start", "consider_start (window pass)"),
        (ukf, "passed_peak", "passed_peak"),
        (health, "polarity_check", "polarity_check (health)"),
    ):
        timed(owner, name, part)
    ffo = pre.far_field_offsets

    def far_field(*a, **k):
        part = "far_field_offsets with a covariance (_start's)" if len(a) >= 5 or "p" in k else \
            "far_field_offsets without (the refit's)"
        c0 = time.process_time()
        out = ffo(*a, **k)
        T[part] += time.process_time() - c0
        N[part] += 1
        return out

    pre.far_field_offsets = far_field
    timed(ukf, "run_filter", "backlog filter run (run_filter in _start)")
    timed(ukf, "offsets_filter", "backlog filter run (offsets_filter in _start)")
    fn = ukf.Tracker._try_start

    def try_start(self):
        a0, c0, an0 = self.attempts, time.process_time(), T["analyse_channels (channel analysis)"]
        out = fn(self)
        dc = time.process_time() - c0
        T["Tracker._try_start (each try)"] += dc
        N["Tracker._try_start (each try)"] += 1
        TRIES.append((self._n, dc, T["analyse_channels (channel analysis)"] - an0, self.attempts - a0,
                      out is not None))
        return out

    ukf.Tracker._try_start = try_start
    timed(ukf.Tracker, "_start", "Tracker._start (backlog)")
    timed(ukf.Tracker, "_shot", "Tracker._shot (ring -> Shot)")


def feed(shot, cfg=None, block: int = 64):
    """Feed ``shot`` to a fresh Tracker in blocks; per-block CPU and the
    sample the filter started at."""
    from magfilter.estimators.ukf import Tracker

    tr = Tracker(shot.coils, cfg, noise_std=shot.noise_std)
    n = shot.n_samples
    blocks = []
    v = np.ascontiguousarray(shot.voltage)
    started = None
    for a in range(0, n, block):
        b = min(a + block, n)
        c0 = time.process_time()
        tr.step_block(shot.time[a:b], v[a:b])
        dc = time.process_time() - c0
        if started is None and tr.running:
            started = tr.init[0]
        blocks.append((a, b, dc, tr.running))
    return tr, blocks, started


def report(label: str, tr, blocks, started) -> list[str]:
    total = sum(b[2] for b in blocks)
    run_cpu = sum(b[2] for b in blocks if b[3] and b[0] > (started or 0))
    run_n = sum(b[1] - b[0] for b in blocks if b[3] and b[0] > (started or 0))
    out = [f"### {label}", "",
           f"whole feed: {total * 1e3:.1f} ms CPU over {blocks[-1][1]} samples ({total / blocks[-1][1] * 1e6:.1f} us a "
           f"sample); the filter started at sample {started} (init[0]); tries (Tracker.attempts) {tr.attempts}; "
           f"blocks after the start's block: {run_cpu * 1e3:.1f} ms over {run_n} samples "
           f"({run_cpu / max(run_n, 1) * 1e6:.1f} us a sample)", "",
           "| block | samples | CPU (ms) | running after |", "|---|---|---|---|"]
    for a, b, dc, r in blocks:
        if dc > 0.5e-3 or not r:
            out.append(f"| {a // 64} | {a}-{b - 1} | {dc * 1e3:.2f} | {r} |")
    out += ["", "(blocks under 0.5 ms once running left out)", "",
            "| part (nested: a part's CPU includes the parts it calls) | calls | CPU (ms) |", "|---|---|---|"]
    for k in sorted(T, key=lambda k: -T[k]):
        out.append(f"| {k} | {N[k]} | {T[k] * 1e3:.2f} |")
    out += ["", "| attempt at sample (end) | window (samples) | solves | GN passes | line-guess fits | far-field "
            "refits | accepted | CPU (ms) |", "|---|---|---|---|---|---|---|---|"]
    for e, s, p, g, w, ok, r, dc in LOG:
        out.append(f"| {e} | {w} | {s} | {p} | {g} | {r} | {ok} | {dc * 1e3:.2f} |")
    out += ["", "| try (Tracker._try_start) at samples held | CPU (ms) | of it analyse_channels (ms) | Tracker "
            "attempts | started |", "|---|---|---|---|---|"]
    for n, dc, an, at, ok in TRIES:
        out.append(f"| {n} | {dc * 1e3:.2f} | {an * 1e3:.2f} | {at} | {ok} |")
    info = tr.start_info
    out += ["", f"start info: init_source={info.get('init_source')}, init_window_first="
            f"{info.get('init_window_first')}, init_sample={info.get('init_sample')}, "
            f"auto_far_refit={'auto_far_refit' in info}, auto_consider_start={info.get('auto_consider_start')!r}",
            f"auto_init: {info.get('auto_init')}", ""]
    return out


def reset() -> None:
    T.clear()
    N.clear()
    LOG.clear()
    TRIES.clear()


def profiled(shot, top: int = 30) -> list[str]:
    """A third (steady) feed under cProfile: the functions with the most own
    time (cProfile's overhead inflates the small Python calls)."""
    import cProfile
    import io
    import pstats

    reset()
    pr = cProfile.Profile()
    pr.enable()
    feed(shot)
    pr.disable()
    buf = io.StringIO()
    st = pstats.Stats(pr, stream=buf)
    st.sort_stats("tottime").print_stats(top)
    st.sort_stats("cumulative").print_stats(top + 10)
    body = []
    for ln in buf.getvalue().splitlines():
        if "site-packages" in ln:
            ln = ln[:ln.find("/")] + ln[ln.find("site-packages"):]
        body.append(ln.rstrip())
    return ["### run 3 (steady) under cProfile: own time, then cumulative", "", "```"] + \
        [b for b in body if b.strip()] + ["```", ""]


def alternated(shot, pairs: int) -> list[str]:
    """Each what-if against the defaults in alternated pairs in this process
    (default, what-if, default, what-if, ...): the CPU of the blocks up to and
    including the one the filter started in (the start's cost), median of each
    side and of the pair differences; the sample the filter started at."""
    from magfilter.config import as_config
    from magfilter.estimators.ukf import Tracker

    def start_cpu(cfg, kw) -> tuple[float, int]:
        tr = Tracker(shot.coils, cfg, noise_std=shot.noise_std, **kw)
        v = np.ascontiguousarray(shot.voltage)
        c0 = time.process_time()
        for a in range(0, shot.n_samples, 64):
            tr.step_block(shot.time[a:a + 64], v[a:a + 64])
            if tr.running:
                return time.process_time() - c0, int(tr.init[0])
        return time.process_time() - c0, -1

    whatifs = (("[seed] start_passes 2", {"seed": {"start_passes": 2}}, {}),
               ("[seed] start_passes 1", {"seed": {"start_passes": 1}}, {}),
               ("Tracker retry 32", None, {"retry": 32}),
               ("Tracker retry 8", None, {"retry": 8}))
    out = [f"### alternated pairs ({pairs} each, one process): CPU of the blocks up to the start (ms)", "",
           "| what-if (not a default) | default: median | what-if: median | median pair difference | started at "
           "(default, what-if) |", "|---|---|---|---|---|"]
    base = as_config(None)
    for what, over, kw in whatifs:
        cfg = as_config(over)
        a, b = [], []
        for _ in range(pairs):
            reset()
            ca, ka = start_cpu(base, {})
            reset()
            cb, kb = start_cpu(cfg, kw)
            a.append(ca)
            b.append(cb)
        d = np.median(np.subtract(b, a))
        out.append(f"| {what} | {np.median(a) * 1e3:.1f} | {np.median(b) * 1e3:.1f} | **{d * 1e3:+.1f}** | "
                   f"{ka}, {kb} |")
    return out + [f"(load {os.getloadavg()[0]:.1f} after)", ""]


def single_attempts(shot) -> list[str]:
    """One fresh BatchStart attempt (no warm start: the line guesses) at each of
    the default search's attempt samples, on the samples held then with their
    channel analysis (as the Tracker's), timed twice: what a first attempt
    costs wherever it is made (the case of a search whose first attempt is
    the accepted one)."""
    import dataclasses

    from magfilter.config import Config
    from magfilter.data import Shot
    from magfilter.estimators.trajectory import BatchStart
    from magfilter.preprocess import analyse_channels

    out = ["### a lone cold attempt (fresh BatchStart, line guesses) at each attempt sample", "",
           "| end | CPU (ms), twice | solves | line-guess fits | accepted |", "|---|---|---|---|---|"]
    for end in (417, 433, 449, 465):
        m = end + 2
        ps = Shot(shot.time[:m], shot.voltage[:m], shot.coils, noise_std=shot.noise_std, source="stream")
        ch = analyse_channels(ps)
        cpus = []
        for _ in range(2):
            bs = BatchStart(Config(), offsets=True, from_record=True)
            c0 = time.process_time()
            got = bs.attempt(ps, dataclasses.replace(ch), m - 2, max(int(ch.trigger), 0))
            cpus.append(time.process_time() - c0)
        out.append(f"| {end} | {cpus[0] * 1e3:.2f}, {cpus[1] * 1e3:.2f} | {bs.solves} | {bs.guesses.fits} | "
                   f"{got is not None} |")
    return out + [""]


def voltage_calls(shot) -> list[str]:
    """CPU of one compiled dipole-voltage call (``coil_voltages_compiled``,
    what ``far_field_offsets``' window prediction makes 25 times for its
    central-difference Jacobian) on 200 samples and on 25 x 200 at once:
    whether batching the 25 calls could save anything."""
    from magfilter.physics import coil_voltages_compiled

    co = shot.coils
    out = ["### the compiled dipole voltages: one 200-sample window vs 25 at once (200 calls each)", "",
           "| samples a call | CPU a call (ms) |", "|---|---|"]
    for n in (200, 25 * 200):
        st = np.zeros((n, 12))
        st[:, 0], st[:, 2], st[:, 3], st[:, 8] = 0.5, 1.0, -100.0, 1.0
        coil_voltages_compiled(st, co.position, co.axis, co.sensitivity)
        c0 = time.process_time()
        for _ in range(200):
            coil_voltages_compiled(st, co.position, co.axis, co.sensitivity)
        out.append(f"| {n} | {(time.process_time() - c0) / 200 * 1e3:.3f} |")
    return out + [f"(load {os.getloadavg()[0]:.1f} after)", ""]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=None)
    ap.add_argument("--whatif", action="store_true", help="also a few config what-ifs (not defaults)")
    ap.add_argument("--voltages", action="store_true", help="only the compiled voltages' cost a call")
    args = ap.parse_args()
    shot = shot_at(100e3)
    if args.voltages:
        print("\n".join([f"# start_cost.py --voltages, commit {provenance_commit()}, "
                         f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, load {os.getloadavg()[0]:.1f}", ""]
                        + voltage_calls(shot)))
        return
    instrument()
    lines = [f"# start_cost.py, commit {provenance_commit()}, {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, "
             f"load {os.getloadavg()[0]:.1f}", ""]
    for label in ("run 1 (first calls: compilation / cache loads included)", "run 2 (steady, same process)"):
        reset()
        got = feed(shot)
        lines += report(label, *got)
        lines.append(f"(load {os.getloadavg()[0]:.1f} after)")
        lines.append("")
    lines += profiled(shot)
    if args.whatif:
        from magfilter.config import as_config
        from magfilter.estimators.ukf import Tracker

        for what, over, kw in (("[seed] start_passes 2", {"seed": {"start_passes": 2}}, {}),
                               ("[seed] start_passes 1", {"seed": {"start_passes": 1}}, {}),
                               ("Tracker retry 32 (tries spaced 32 samples)", None, {"retry": 32}),
                               ("Tracker retry 8 (tries spaced 8 samples)", None, {"retry": 8})):
            reset()
            tr = Tracker(shot.coils, as_config(over), noise_std=shot.noise_std, **kw)
            v = np.ascontiguousarray(shot.voltage)
            blocks, started = [], None
            for a in range(0, shot.n_samples, 64):
                b = min(a + 64, shot.n_samples)
                c0 = time.process_time()
                tr.step_block(shot.time[a:b], v[a:b])
                blocks.append((a, b, time.process_time() - c0, tr.running))
                if started is None and tr.running:
                    started = tr.init[0]
            lines += report(f"what-if: {what} (not a default)", tr, blocks, started)
            lines.append(f"(load {os.getloadavg()[0]:.1f} after)")
            lines.append("")
        lines += single_attempts(shot)
        lines += alternated(shot, 8)
    text = "\n".join(lines)
    import re

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    text = text.replace(root + os.sep, "").replace(os.getcwd(), ".")
    text = re.sub(r"/\S*/site-packages/", "site-packages/", text).replace(os.path.expanduser("~"), "~")
    print(text)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text + "\n")


if __name__ == "__main__":
    main()
