"""What every estimator shares: configuration, track assembly, local
derivatives, and parallel per-sample work with a progress bar."""

from __future__ import annotations

import logging
import os
import signal
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
from scipy.optimize import least_squares, minimize
from tqdm import tqdm

from ..angles import finish_track
from ..config import check_keys, check_ranges, read_toml
from ..data import MagfilterError, Shot, Track

log = logging.getLogger(__name__)

DEFAULTS: dict[str, dict[str, Any]] = {
    "model": {"q_accel": 1e6, "q_dipole": 1e10, "estimate_noise": False, "model_error": 0.0, "source": "auto",
              "shape": []},
    "seed": {"min_channels": 6, "max_position_std": 0.02, "init_position_std": 0.003, "snr": 20.0, "min_relative_signal": 0.02,
             "far_field_correction": True, "workers": 2,
             "chunk": 64, "derivative_half_width": 3, "init_window": 8},
    "ukf": {"alpha": 1.0, "beta": 2.0, "kappa": 0.0, "gate": 6.0,
            "divergence_window": 50, "backend": "fast", "update": "iekf", "iterations": 1,
            "smoother_passes": 1, "recoveries": 3},
    "graph": {"robust": "huber", "robust_k": 3.0, "max_iterations": 30, "calibrate": "auto",
              "offset_prior": 10.0, "gain_prior": 0.1, "lag": 0.0005, "fixedlag_solver": "filter",
              "max_position_std": 0.01, "drag_model": "none",
              "pretrigger_offsets": "variables", "drag_q_accel": 0.0},
    "health": {"polarity_check": True, "gain_check": True, "offsets": "auto"},
}


class UndeterminedShot(MagfilterError):
    """A valid shot whose data never determine the state (too weak, too few
    channels): not bad input, so the estimators give an all-invalid track
    (:func:`undetermined_track`) instead of refusing it."""


def undetermined_track(shot: Shot, method: str, why: str) -> Track:
    """All samples ``valid = False``, with a warning and the reason in the
    track's ``auto_undetermined`` attr."""
    import warnings

    from ..preprocess import MagfilterWarning

    warnings.warn(f"{shot.source}: {method}: {why}; the track is written with every sample invalid",
                  MagfilterWarning, stacklevel=3)
    n = shot.n_samples
    return make_track(shot, method, np.full((n, 12), np.nan), np.full((n, 12, 12), np.nan), np.zeros(n, bool),
                      {"auto_undetermined": why})


def channels_of(shot: Shot, cfg: dict | None = None):
    """The shot's channel analysis and health
    (:func:`magfilter.preprocess.analyse_channels`); if ``[health]
    gain_check`` says so (default), channels with a gain or range slip
    (:func:`magfilter.plausibility.gain_suspects`) left out like flipped
    ones; and, if ``[health] polarity_check`` says so (default), the flipped channels
    (:func:`magfilter.estimators.pointwise.polarity_check`: a whole-record
    check, to turn off where strict causality matters more than a miswired
    channel), with a warning naming them."""
    import warnings

    from ..preprocess import MagfilterWarning, analyse_channels
    from .pointwise import polarity_check

    cfg = cfg or load_config()
    ch = analyse_channels(shot)
    if cfg["health"].get("gain_check", True):
        from ..plausibility import gain_suspects

        ch.flipped, why = gain_suspects(shot, ch)     # left out like a flipped channel
        if why:
            warnings.warn(f"{shot.source}: {why}", MagfilterWarning, stacklevel=2)
    if cfg["health"]["polarity_check"]:
        before = np.zeros(len(shot.coils), bool) if ch.flipped is None else ch.flipped.copy()
        new = polarity_check(shot, ch)[0] & ~before
        ch.flipped = before | new
        if new.any():
            names = ", ".join(shot.coils.name[c] for c in np.flatnonzero(new))
            warnings.warn(f"{shot.source}: channels whose sign disagrees with the array-wide fit (fix the "
                          f"layout's polarity) left out: {names}", MagfilterWarning, stacklevel=2)
    return ch


def first_pass_offsets(shot: Shot, ch, cfg: dict):
    """DC offsets from the data where no quiet pre-trigger measured them, for
    the methods that cannot estimate them themselves (ukf, rts, fixedlag).

    The first pass is the batch factor graph with the offsets as variables
    (``[graph] calibrate = "offsets"``): every coil's offset is estimated
    jointly with the trajectory.  Its estimates are added to the channels'
    offsets (``offset_samples`` stays 0: see below).  Measured on straight_yaw started 0.7 m out with offsets of 2 noise
    deviations: the graph's offsets are off by 0.2 deviations rms; medians of
    the UKF+RTS residuals (tried first) by 0.5-0.65 (the far field after the
    exit is not zero and the smoother is loose there).  A whole-record step,
    as the polarity check is: ``[health] offsets = "pretrigger"`` turns it
    off where strict causality matters.

    Returns
    -------
    ch : Channels
        A copy with the offsets and ``offset_source`` set (unchanged when
        the first pass fails or does not raise the likelihood).
    info : dict
        ``auto_offsets``: what was done.
    """
    import copy
    import dataclasses
    import warnings

    if ch.offsets_measured or cfg["health"].get("offsets", "auto") != "auto":
        return ch, {"auto_offsets": "pretrigger" if ch.offsets_measured else "none (not measured)"}
    from .graph import batch

    sub = copy.deepcopy(cfg)
    sub["health"]["offsets"] = "pretrigger"
    sub["graph"]["calibrate"] = "offsets"
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            tr = batch(shot, sub)
    except (MagfilterError, np.linalg.LinAlgError, ValueError, RuntimeError) as e:
        return ch, {"auto_offsets": f"none (first pass failed: {e})"}
    d = np.nan_to_num(np.asarray(tr.info["offset_estimate_V"], float))
    # offset_samples stays 0: the graph's offset std is taken as a one-sample
    # error in the seed's integrated-field variance (claiming the graph's
    # own std made the seed over-confident: measured on straight_yaw started
    # 0.7 m out with offsets, rts 0.80 -> 0.60 mm and graph 1.37 -> 0.90 mm
    # without the claim)
    new = dataclasses.replace(ch, offset=ch.offset + d, offset_source="first pass (graph offset variables)")
    # keep them only if the UKF's innovation likelihood of the record says so,
    # less one unit per estimated offset (data-estimated offsets are weakly
    # determined on a late start: measured, they cost accuracy when the true
    # offsets are zero and win when they are not)
    from . import ukf
    from .pointwise import initial_state

    u = cfg["ukf"]
    qa, qd = float(cfg["model"]["q_accel"]), float(cfg["model"]["q_dipole"])
    ll = []
    for cand in (ch, new):
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                init = initial_state(shot, cfg, cand)[:3]
                run = ukf.run_filter(shot, qa, qd, init, cand, u["alpha"], u["beta"], u["kappa"], u["gate"],
                                     u.get("backend", "fast"))
            seen = np.zeros(shot.n_samples, bool)
            seen[max(init[0], 0):] = True
            ll.append(float(np.nansum(run.loglik[seen])) - 0.5 * u["gate"] ** 2 * float(run.rejected.sum()))
        except (MagfilterError, np.linalg.LinAlgError, ValueError):
            ll.append(-np.inf)
    penalty = float(np.sum(ch.usable(shot.voltage).any(axis=0)))
    gain = ll[1] - ll[0] - penalty
    if not gain > 0:
        return ch, {"auto_offsets": f"none: the first-pass offsets did not raise the UKF likelihood "
                                    f"(by {gain:.3g} after the {penalty:.0f}-offset penalty)"}
    new.offset_source += f" (log-likelihood +{gain:.3g})"
    return new, {"auto_offsets": f"first pass: graph with the offsets as variables (UKF log-likelihood "
                                 f"+{gain:.3g} after the {penalty:.0f}-offset penalty)"}


def load_config(path: str | Path | None = None, overrides: dict | None = None) -> dict:
    """Defaults, updated from a TOML config file and then from ``overrides``.

    The file's tables are ``[model]`` (``q_accel`` m^2/s^3, ``q_dipole``
    A^2 m^4/s^3), ``[seed]`` (the AFRL baselines), ``[ukf]`` and ``[graph]``;
    keys it omits keep the defaults; unknown keys are an error.
    """
    cfg = {k: dict(v) for k, v in DEFAULTS.items()}
    doc = read_toml(path) if path else {}
    src = str(path)
    check_keys(doc, dict.fromkeys(DEFAULTS, dict), src, "")
    for layer in (doc, overrides or {}):
        for table, vals in layer.items():
            allowed = {k: (float if type(v) in (int, float) else type(v)) for k, v in DEFAULTS[table].items()}
            if table == "graph":
                allowed["calibrate"] = (bool, str)
            check_keys(vals, allowed, src, table)
            cfg[table].update(vals)
    check_ranges(cfg, src if path else "config")
    if cfg["graph"]["calibrate"] not in (True, False, "auto", "offsets", "test"):
        raise MagfilterError(src, "graph.calibrate", "must be true, false, \"auto\", \"offsets\" or \"test\", "
                                                     f"got {cfg['graph']['calibrate']!r}")
    return cfg


def channel_report(shot: Shot, ch) -> dict[str, str]:
    """Which channels an estimator used, and what it masked and why.

    Returns
    -------
    dict with ``channels_used`` (names of channels with any usable sample)
    and ``channels_masked`` (``name:reason count`` for every masked sample
    count, e.g. ``s2y:spikes 9``; ``dead`` and ``flipped`` mask a whole
    channel).
    """
    names = shot.coils.name
    used = ch.usable(shot.voltage).any(axis=0)
    masked = []
    for reason, cnt in ch.masked_counts(shot.voltage).items():
        masked += [f"{names[c]}:{reason} {int(cnt[c])}" for c in np.flatnonzero(cnt)]
    return {"channels_used": ",".join(names[c] for c in np.flatnonzero(used)),
            "channels_masked": ",".join(masked)}


def make_track(shot: Shot, method: str, state: np.ndarray, cov: np.ndarray, valid: np.ndarray,
               info: dict | None = None, ch=None) -> Track:
    """Assemble a contract track: angles, their std and the target-plane
    events; with the channel analysis ``ch``, also the channels used and
    masked (:func:`channel_report`) in the info."""
    state = np.array(state, float)
    cov = np.array(cov, float)
    valid = np.asarray(valid, bool) & np.all(np.isfinite(state), axis=1) & np.all(np.isfinite(cov), axis=(1, 2))
    info = dict(info or {})
    if ch is not None:
        info.update(channel_report(shot, ch))
        info.update({k: v for k, v in ch.auto_attrs().items() if k not in info})
    tr = Track(shot.time.copy(), state, cov, valid, method, shot.source, info=info)
    planes = {"entry": shot.entry_x, "exit": shot.exit_x}
    return finish_track(tr, shot.nose_sign, planes)


def local_derivative(t: np.ndarray, y: np.ndarray, var: np.ndarray, ok: np.ndarray,
                     half: int = 3) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Derivative of a sampled sequence by a local quadratic fit.

    At each sample, a polynomial (quadratic with 5 or more valid neighbours
    within ``half`` samples, else linear with 2 or more) is fitted to the valid
    samples of the window; its slope at the sample is the derivative, and its
    variance follows from the per-sample covariances, taken as independent.

    Parameters
    ----------
    t : (N,) array
    y : (N, D) array
    var : (N, D, D) array
        Covariance of each sample.
    ok : (N,) bool array

    Returns
    -------
    dy : (N, D) array
    dvar : (N, D, D) array
    defined : (N,) bool array
    """
    n, d = y.shape
    dy = np.full((n, d), np.nan)
    dvar = np.full((n, d, d), np.nan)
    defined = np.zeros(n, bool)
    for k in np.flatnonzero(ok):
        lo, hi = max(0, k - half), min(n, k + half + 1)
        idx = np.arange(lo, hi)[ok[lo:hi]]
        if idx.size < 2:
            continue
        deg = 2 if idx.size >= 5 else 1
        tau = t[idx] - t[k]
        a = np.vander(tau / (np.ptp(tau) or 1.0), deg + 1, increasing=True)
        coef = np.linalg.pinv(a)[1] / (np.ptp(tau) or 1.0)
        dy[k] = coef @ y[idx]
        dvar[k] = np.einsum("j,jab->ab", coef ** 2, var[idx])
        defined[k] = True
    return dy, dvar, defined


def nm_then_lm(resid: Callable[[np.ndarray], np.ndarray], jac: Callable[[np.ndarray], np.ndarray],
               x0: np.ndarray, step: np.ndarray) -> tuple[float, np.ndarray, int]:
    """The AFRL report's fit: Nelder-Mead (MATLAB ``fminsearch``), then
    Levenberg-Marquardt (``nlinfit``) from its result; the lower sum of
    squares wins.

    Nelder-Mead uses ``fminsearch``'s defaults, as the report did: TolX =
    TolFun = 1e-4 and at most 200 iterations and evaluations per parameter,
    from a simplex of the given ``step`` around ``x0``.

    Returns
    -------
    cost : float
        Sum of squared residuals of the winner.
    x : array
    which : int
        1 for Nelder-Mead, 2 for Levenberg-Marquardt (the report's labels).
    """
    n = x0.size
    f = lambda x: float(np.sum(resid(x) ** 2))  # noqa: E731
    nm = minimize(f, x0, method="Nelder-Mead",
                  options={"initial_simplex": np.vstack([x0, x0 + np.diag(step)]), "xatol": 1e-4,
                           "fatol": 1e-4, "maxiter": 200 * n, "maxfev": 200 * n})
    cand = [(float(nm.fun), nm.x, 1)]
    try:
        lm = least_squares(lambda x: np.array(resid(x)), nm.x, jac=jac, method="lm", xtol=1e-12, ftol=1e-12)
        cand.append((float(2 * lm.cost), lm.x, 2))
    except (ValueError, np.linalg.LinAlgError):
        pass
    return min(cand, key=lambda c: c[0])


def ls_covariance(jac: np.ndarray, cost: float, n_params: int) -> np.ndarray:
    """Covariance of a whitened least-squares fit, ``(J^T J)^-1`` scaled by the
    reduced chi-square where that exceeds one; from the SVD of J, so it is
    symmetric positive semi-definite even when J is nearly singular (then
    the poorly determined directions get huge variances, not negative ones)."""
    dof = max(jac.shape[0] - n_params, 1)
    try:
        _, s, vt = np.linalg.svd(jac, full_matrices=False)
    except np.linalg.LinAlgError:
        return np.full((n_params, n_params), np.inf)
    if s.size < n_params or not s[-1] > 0:
        return np.full((n_params, n_params), np.inf)
    cov = (vt.T / s ** 2) @ vt
    return 0.5 * (cov + cov.T) * max(1.0, cost / dof)


def _chunks(index: np.ndarray, size: int) -> list[np.ndarray]:
    """Split sample indices into runs of consecutive samples, at most ``size`` long."""
    if index.size == 0:
        return []
    breaks = np.flatnonzero(np.diff(index) > 1) + 1
    runs = np.split(index, breaks)
    out = []
    for r in runs:
        out.extend(r[i:i + size] for i in range(0, r.size, size))
    return out


def run_chunks(fn: Callable[[np.ndarray], Any], index: np.ndarray, size: int, workers: int,
               progress: bool, desc: str) -> list[tuple[np.ndarray, Any]]:
    """Run ``fn`` on runs of consecutive sample indices, on ``workers``
    processes, with a progress bar counting samples.

    ``fn`` must be picklable (a module-level function or a partial of one).
    """
    chunks = _chunks(np.asarray(index), size)
    workers = max(1, min(int(workers), os.cpu_count() or 1, len(chunks) or 1))
    total = int(sum(c.size for c in chunks))
    log.debug("%s: %d samples in %d chunks on %d worker(s)", desc, total, len(chunks), workers)
    bar = tqdm(total=total, desc=desc, unit="sample", disable=not progress, leave=False)
    out: list[tuple[np.ndarray, Any]] = []
    try:
        if workers == 1:
            for c in chunks:
                out.append((c, fn(c)))
                bar.update(c.size)
        else:
            # workers ignore Ctrl-C (the terminal sends it to them too); the parent
            # stops them without waiting for the queued chunks
            pool = ProcessPoolExecutor(max_workers=workers, initializer=worker_init)
            try:
                futs = [(c, pool.submit(fn, c)) for c in chunks]
                for c, fu in futs:
                    out.append((c, fu.result()))
                    bar.update(c.size)
            except BaseException:
                stop_pool(pool)
                raise
            pool.shutdown()
    finally:
        bar.close()
    return out


def worker_init() -> None:
    """Pool worker set-up: ignore Ctrl-C (the parent handles it), take the
    default SIGTERM, and die with the parent (Linux ``PR_SET_PDEATHSIG``),
    so no worker outlives a killed run holding its pipes."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, int(signal.SIGKILL), 0, 0, 0)   # PR_SET_PDEATHSIG = 1
    except (OSError, AttributeError):
        pass


def stop_pool(pool: ProcessPoolExecutor) -> None:
    """Stop a pool now: cancel its queue and kill its workers (they may be
    mid-chunk; nothing of theirs is wanted once the parent gives up)."""
    procs = list(getattr(pool, "_processes", {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for p in procs:
        try:
            p.kill()
        except (OSError, ValueError, AttributeError):
            pass
    for p in procs:
        try:
            p.join(5)
        except (OSError, ValueError, AssertionError, AttributeError):
            pass


def block_covariance(blocks: Sequence[tuple[slice, np.ndarray]], n: int) -> np.ndarray:
    """(N, 12, 12) covariance from diagonal blocks ``(slice, (N, k, k) array)``."""
    cov = np.zeros((n, 12, 12))
    for sl, b in blocks:
        cov[:, sl, sl] = b
    return cov
