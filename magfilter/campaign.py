"""Monte Carlo evaluation campaigns: scenarios x layouts x noise x methods x seeds.

Each job simulates one shot (a built-in scenario, or ``process_model``: a
shot drawn from the filters' own model, which starts from a known prior),
tracks it with every method, and scores each track against the truth and the
posterior Cramér-Rao bound (:mod:`magfilter.bounds`).  Jobs run on the local
cores (a process pool) or, given an address, on a Dask cluster.  The table
averages the scores over seeds.
"""

from __future__ import annotations

import itertools
import time
import warnings
from concurrent.futures import as_completed
from dataclasses import dataclass

import numpy as np
from tqdm import tqdm

from .angles import derived_angles, wrap
from .data import ANGLE_NAMES, MagfilterError, Shot, Track
from .evaluate import array_region, track_errors, truth_events
from .models import state_scale

CAUSAL = ("ukf",)
"""Methods scored against the filter bound; the others against the smoother bound."""

PROCESS_MODEL = "process_model"
PM_X0 = np.r_[-0.6, 0.02, 0.01, 300.0, 0.0, 0.0, 2.0, 0.0, 0.0, 0.0, 0.0, 0.0]
PM_P0 = np.diag(np.r_[[1e-3 ** 2] * 3, [5.0 ** 2] * 3, [0.02 ** 2] * 3, [20.0 ** 2] * 3])
PM_RATE, PM_SAMPLES = 5e4, 200


@dataclass(frozen=True)
class Job:
    """One simulated shot and the methods to run on it."""

    scenario: str
    layout: str | None
    noise: float
    seed: int
    methods: tuple[str, ...]


def make_shot(job: Job) -> Shot:
    """The job's shot.  ``process_model`` draws 200 samples at 50 kHz from
    the default process model (``q`` of :class:`magfilter.config.ModelConfig`)
    through the layout (default ``eight``), noise relative to the largest
    peak-to-peak voltage as for the scenarios."""
    from .config import ModelConfig
    from .layouts import load_layout
    from .scenario import load_scenario, simulate, simulate_process_model

    if job.scenario != PROCESS_MODEL:
        coils = load_layout(job.layout) if job.layout else None
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return simulate(load_scenario(job.scenario), coils, job.noise, job.seed)
    coils = load_layout(job.layout or "eight")
    t = np.arange(PM_SAMPLES) / PM_RATE
    m = ModelConfig()
    shot = simulate_process_model(coils, t, PM_X0, PM_P0, m.q_accel, m.q_dipole, 0.0, job.seed)
    sigma = job.noise * float(np.max(np.ptp(shot.voltage, axis=0)))
    rng = np.random.default_rng(10_000 + job.seed)
    shot.voltage = shot.voltage + sigma * rng.standard_normal(shot.voltage.shape)
    shot.noise_std = np.full(len(coils), max(sigma, 1e-12))
    return shot


def score(shot: Shot, track: Track, bound: np.ndarray | None, seconds: float) -> dict[str, float]:
    """Scores of one track inside the array: position and attitude RMSE, RMSE
    over the bound's, 95 % coverage of position (3-D ellipsoid) and of each
    angle (1.96 sigma), mean 12-state NEES, entry/exit angle errors (RMS over
    the six angles) and the fraction of them inside their 95 % intervals,
    and microseconds per sample."""
    e = track_errors(shot, track)
    ok = array_region(shot) & track.valid
    out = {"n_valid": e["n_valid"], "n_region": e["n_region"], "us_per_sample": 1e6 * seconds / shot.n_samples}
    if not ok.any():
        return out
    out.update(pos_rmse_mm=e["pos_rmse_mm"], att_rmse_deg=e["att_rmse_deg"], pos_cov95=e["pos_coverage95"])
    if bound is not None:
        b = ok & np.all(np.isfinite(bound[:, 0, :3]), axis=1)
        if b.any():
            err = track.state[b, :3] - shot.truth[b, :3]
            out["rmse_over_bound"] = float(np.sqrt(np.mean(np.sum(err ** 2, axis=1))
                                                   / np.mean(np.trace(bound[b, :3, :3], axis1=1, axis2=2))))
    ta = derived_angles(shot.truth[ok], shot.nose_sign)
    inside = [np.abs(wrap(track.angles[k][ok] - ta[k])) <= 1.96 * track.angles_std[k][ok] for k in ANGLE_NAMES]
    out["ang_cov95"] = float(np.mean(inside))
    s = state_scale(shot.truth[ok][len(shot.truth[ok]) // 2])
    es = (track.state[ok] - shot.truth[ok]) / s
    ps = track.covariance[ok] / np.outer(s, s)[None]
    try:
        out["nees"] = float(np.mean(np.einsum("ni,ni->n", es, np.linalg.solve(ps, es[..., None])[..., 0])))
    except np.linalg.LinAlgError:
        out["nees"] = float("nan")
    truth_ev = truth_events(shot) if shot.entry_x is not None else {}
    for ev, tv in truth_ev.items():
        if ev not in track.events:
            continue
        d = np.array([wrap(track.events[ev][k] - tv[k]) for k in ANGLE_NAMES])
        sd = np.array([track.events[ev][k + "_std"] for k in ANGLE_NAMES])
        out[f"{ev}_ang_err_deg"] = float(np.sqrt(np.mean(d ** 2)))
        out[f"{ev}_cov95"] = float(np.mean(np.abs(d) <= 1.96 * sd))
    return out


def run_job(job: Job) -> list[dict]:
    """Simulate, bound and track one shot with each method; one row per method."""
    from .bounds import bounds
    from .config import load_config
    from .estimators import run_method
    from .estimators.seed import initial_state
    from .preprocess import analyse_channels

    shot = make_shot(job)
    cfg = load_config(overrides={"seed": {"workers": 1}})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            ch = analyse_channels(shot)
            k0, _, p0, _ = initial_state(shot, cfg, ch)
            first = k0 if shot.prior is not None else min(k0, ch.trigger)   # the smoothers' backward extension
            filt, smooth = bounds(shot, cfg.model.q_accel, cfg.model.q_dipole, p0, k0, first=first)
        except (MagfilterError, np.linalg.LinAlgError):
            filt = smooth = None
    rows = []
    base = {"scenario": job.scenario, "layout": job.layout or shot.attrs.get("layout", "eight"),
            "noise": job.noise, "seed": job.seed}
    for method in job.methods:
        t0 = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            try:
                tr = run_method(shot, method, {"seed": {"workers": 1}})
            except Exception as err:
                rows.append({**base, "method": method, "failed": f"{type(err).__name__}: {err}"})
                continue
        secs = time.perf_counter() - t0
        rows.append({**base, "method": method, **score(shot, tr, filt if method in CAUSAL else smooth, secs)})
    return rows


def _pool_worker(parent: int | None) -> None:
    """A campaign pool worker: dies with the parent, then loads the kernels."""
    from .estimators.common import worker_init

    worker_init(parent)
    warm_up()


def warm_up() -> None:
    """Load the compiled kernels in this process (so that the first job's
    time per sample does not include it)."""
    from .estimators import run_method

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        shot = make_shot(Job(PROCESS_MODEL, None, 0.001, 0, ()))
        run_method(shot, "rts")


def jobs_of(scenarios, layouts, noises, methods, seeds: int) -> list[Job]:
    """Every combination; ``None`` in ``layouts`` is each scenario's own layout."""
    return [Job(s, lay, float(n), seed, tuple(methods))
            for s, lay, n, seed in itertools.product(scenarios, layouts, noises, range(seeds))]


def run_campaign(jobs: list[Job], workers: int = 2, dask_address: str | None = None,
                 progress: bool = True) -> list[dict]:
    """Run jobs locally (``workers`` processes) or on a Dask cluster."""
    rows: list[dict] = []
    bar = tqdm(total=len(jobs), desc="campaign", unit="shot", disable=not progress)
    try:
        if dask_address:
            from distributed import Client
            from distributed import as_completed as dask_completed

            with Client(dask_address) as client:
                client.run(warm_up)
                for fut in dask_completed(client.map(run_job, jobs, pure=False)):
                    rows += fut.result()
                    bar.update()
        elif workers <= 1:
            warm_up()
            for job in jobs:
                rows += run_job(job)
                bar.update()
        else:
            from .estimators.common import worker_pool

            # Ctrl-C, SIGTERM, a failed job: no worker outlives us
            with worker_pool(workers, _pool_worker) as pool:
                for fut in as_completed([pool.submit(run_job, j) for j in jobs]):
                    rows += fut.result()
                    bar.update()
    finally:
        bar.close()
    return rows


COLUMNS = [("pos_rmse_mm", "pos RMSE mm", "{:.3f}"), ("rmse_over_bound", "RMSE / bound", "{:.2f}"),
           ("att_rmse_deg", "att RMSE deg", "{:.3f}"), ("pos_cov95", "pos cov95", "{:.2f}"),
           ("ang_cov95", "angle cov95", "{:.2f}"), ("nees", "NEES (12)", "{:.1f}"),
           ("entry_ang_err_deg", "entry err deg", "{:.3f}"), ("exit_ang_err_deg", "exit err deg", "{:.3f}"),
           ("entry_cov95", "entry cov95", "{:.2f}"), ("us_per_sample", "us/sample", "{:.0f}")]


def table(rows: list[dict]) -> str:
    """Markdown table: the mean over seeds of each score, per scenario,
    layout, noise and method; ``seeds`` counts the runs that finished out of
    those tried (the failures are listed under the table); ``valid`` is the
    fraction of in-array samples with an estimate, over all seeds."""
    keys = sorted({(r["scenario"], r["layout"], r["noise"], r["method"]) for r in rows},
                  key=lambda k: (k[0], k[1], k[2], METHOD_ORDER.get(k[3], 99)))
    head = "| scenario | layout | noise | method | seeds | valid | " + " | ".join(c[1] for c in COLUMNS) + " |"
    lines = [head, "|" + "---|" * (6 + len(COLUMNS))]
    for key in keys:
        grp = [r for r in rows if (r["scenario"], r["layout"], r["noise"], r["method"]) == key]
        ok = [r for r in grp if "failed" not in r]
        valid = sum(r.get("n_valid", 0) for r in ok) / max(sum(r.get("n_region", 0) for r in ok), 1)
        cells = []
        for name, _, fmt in COLUMNS:
            vals = [r[name] for r in ok if name in r and np.isfinite(r[name])]
            cells.append(fmt.format(float(np.mean(vals))) if vals else "-")
        lines.append(f"| {key[0]} | {key[1]} | {key[2]:g} | {key[3]} | {len(ok)}/{len(grp)} | {valid:.2f} | "
                     + " | ".join(cells) + " |")
    failed = [r for r in rows if "failed" in r]
    if failed:
        lines += ["", "Failed runs:", ""]
        lines += [f"- {r['scenario']} / {r['layout']} / {r['noise']:g} / seed {r['seed']} / {r['method']}: "
                  f"{r['failed']}" for r in failed]
    return "\n".join(lines)


METHOD_ORDER = {m: i for i, m in enumerate(("pointwise", "twosample", "polynomial", "ukf", "rts", "fixedlag",
                                            "graph"))}
