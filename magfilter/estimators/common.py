"""What every estimator shares: configuration, track assembly, local
derivatives, parallel per-sample work with a progress bar, and the source
test's parametric-bootstrap null (:func:`null_threshold`)."""

from __future__ import annotations

import contextlib
import logging
import multiprocessing
import os
import signal
import threading
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from typing import Any

import numpy as np
from scipy.optimize import least_squares, minimize
from scipy.stats import chi2
from scipy.stats import t as t_dist
from tqdm import tqdm

from ..angles import finish_track
from ..data import MagfilterError, Shot, Track

log = logging.getLogger(__name__)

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
               x0: np.ndarray, step: np.ndarray,
               nelder_mead: Callable[[np.ndarray], tuple[float, np.ndarray]] | None = None
               ) -> tuple[float, np.ndarray, int]:
    """The AFRL report's fit: Nelder-Mead (MATLAB ``fminsearch``), then
    Levenberg-Marquardt (``nlinfit``) from its result; the lower sum of
    squares wins.

    Nelder-Mead uses ``fminsearch``'s defaults, as the report did: TolX =
    TolFun = 1e-4 and at most 200 iterations and evaluations per parameter,
    from a simplex of the given ``step`` around ``x0``.  ``nelder_mead``,
    where given, makes that fit instead (``x0 -> (sum of squares, x)``: a
    compiled copy of scipy's, :func:`magfilter.estimators.fluxfit.nelder_mead`).

    Returns
    -------
    cost : float
        Sum of squared residuals of the winner.
    x : array
    which : int
        1 for Nelder-Mead, 2 for Levenberg-Marquardt (the report's labels).
    """
    n = x0.size
    if nelder_mead is None:
        f = lambda x: float(np.sum(resid(x) ** 2))  # noqa: E731
        nm = minimize(f, x0, method="Nelder-Mead",
                      options={"initial_simplex": np.vstack([x0, x0 + np.diag(step)]), "xatol": 1e-4,
                               "fatol": 1e-4, "maxiter": 200 * n, "maxfev": 200 * n})
        nm_cost, nm_x = float(nm.fun), nm.x
    else:
        nm_cost, nm_x = nelder_mead(x0)
    cand = [(nm_cost, nm_x, 1)]
    try:
        lm = least_squares(lambda x: np.array(resid(x)), nm_x, jac=jac, method="lm", xtol=1e-12, ftol=1e-12)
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
            with worker_pool(workers) as pool:
                futs = [(c, pool.submit(fn, c)) for c in chunks]
                for c, fu in futs:
                    out.append((c, fu.result()))
                    bar.update(c.size)
    finally:
        bar.close()
    return out


@contextlib.contextmanager
def worker_pool(workers: int, initializer: Callable[[int | None], None] | None = None
                ) -> Iterator[ProcessPoolExecutor]:
    """A process pool whose workers never outlive a failure of the parent.

    On any exception inside the block (Ctrl-C, SIGTERM, a failed chunk) the
    queue is cancelled and every worker started since the pool was made is
    killed, before the exception goes on.  That includes a worker whose fork
    a signal interrupted before the pool recorded it: the pool does not know
    it, and the interpreter's exit would wait for it for ever.  (Any other
    multiprocessing child the block starts is killed too.)

    Parameters
    ----------
    workers : int
        Number of worker processes.
    initializer : callable, optional
        Run in each worker with the parent's pid (None where the workers are
        not forked from this process); it must call :func:`worker_init` with
        it (the default is :func:`worker_init`).
    """
    before = {p.pid for p in multiprocessing.active_children()}
    forked = (multiprocessing.get_start_method(allow_none=True)
              or multiprocessing.get_all_start_methods()[0]) == "fork"
    pool = ProcessPoolExecutor(max_workers=workers, initializer=initializer or worker_init,
                               initargs=(os.getpid() if forked else None,))
    try:
        _launch(pool)
        yield pool
    except BaseException:
        pool.shutdown(wait=False, cancel_futures=True)
        procs = [p for p in multiprocessing.active_children() if p.pid not in before]   # the pool's among them
        for p in procs:
            with contextlib.suppress(OSError, ValueError, AttributeError):
                p.kill()
        for p in procs:
            with contextlib.suppress(OSError, ValueError, AssertionError, AttributeError):
                p.join(5)
        raise
    pool.shutdown()


HELD_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
"""The signals :func:`_launch` holds while the pool's workers are forked."""


def _launch(pool: ProcessPoolExecutor) -> None:
    """Start the pool's workers now (its first submit forks them all under
    the fork start method), with SIGINT, SIGTERM and SIGHUP held until they
    exist, then delivered to their own handlers.  Python drops an exception
    raised in its after-fork hooks ("Exception ignored in _releaseLock"), so
    a Ctrl-C landing there was lost and the run went on to its end (CI,
    test_interrupted_track_leaves_no_file)."""
    if threading.current_thread() is not threading.main_thread():
        pool.submit(os.getpid)
        return
    old = {s: signal.getsignal(s) for s in HELD_SIGNALS}
    old = {s: h for s, h in old.items() if h is not None}      # handlers not set from Python stay
    got: list[int] = []
    for s in old:
        signal.signal(s, lambda signum, frame: got.append(signum))
    try:
        pool.submit(os.getpid)
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    if got:
        h = old[got[0]]
        if callable(h):
            h(got[0], None)
        elif h == signal.SIG_DFL:
            signal.raise_signal(got[0])


def worker_init(parent: int | None = None) -> None:
    """Pool worker set-up: ignore Ctrl-C (the parent handles it), take the
    default SIGTERM and SIGHUP, and die with the parent (Linux ``PR_SET_PDEATHSIG``),
    so no worker outlives a killed run holding its pipes.

    Parameters
    ----------
    parent : int, optional
        The parent's pid, for forked workers: one whose parent died before
        the death signal was armed exits at once.
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    signal.signal(signal.SIGHUP, signal.SIG_DFL)      # not the parent's (nor _launch's recorder)
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, int(signal.SIGKILL), 0, 0, 0)   # PR_SET_PDEATHSIG = 1
    except (OSError, AttributeError):
        pass
    if parent is not None and os.getppid() != parent:
        os._exit(1)


def block_covariance(blocks: Sequence[tuple[slice, np.ndarray]], n: int) -> np.ndarray:
    """(N, 12, 12) covariance from diagonal blocks ``(slice, (N, k, k) array)``."""
    cov = np.zeros((n, 12, 12))
    for sl, b in blocks:
        cov[:, sl, sl] = b
    return cov


SOURCE_NULL_DRAWS = 24
"""Noise draws of the source test's parametric bootstrap
(:func:`null_threshold`): records simulated at the dipole's solution with
the shot's noise, on each of which the dipole is solved again and the
score test made (``graph.score_null``).  Run where the score exceeds
:data:`SOURCE_NULL_SCREEN`'s quantile of chi^2; the multipole is chosen
only where the score and its one-step ``c_3`` both stand out of it.  The
cost is bounded by the draws: one warm-started solve of the dipole and one
score test each."""

SOURCE_NULL_SEED = 20_261_224
"""Seed of the bootstrap's noise draws (the choice is deterministic)."""

SOURCE_NULL_SCREEN = 0.9
"""The score's chi^2 quantile above which the bootstrap null runs: below it
the dipole stays without it.  The null's 0.999 quantile was never under
this one on the shots measured (graph, 40 point-dipole shots with the null
run on each: 9.5-44; afrl_nosed / afrl_projectile at 25-50 kHz, 1 %:
11.7-18.3; chi2_5's 0.9 quantile is 9.24), so the screen changes no choice
there and saves the draws on most point-dipole shots (4 of those 40 passed
it)."""


def null_threshold(stats: np.ndarray, probability: float = 0.999) -> tuple[float, float, float]:
    """The ``probability`` quantile of the score statistic under the dipole
    on this shot's motion, from its values on parametric-bootstrap draws:
    a scaled chi-square ``g chi^2_h`` matched to their mean and variance.

    The score test is not chi-square on a short or noisy record (1 % far
    point-dipole shots: 4 % over the 0.999 quantile); its null depends on
    the motion.  Draws simulated at the dipole's own solution measure it
    (graph, 1 % far seed 16's point dipole: mean 12.9 over 20 draws, chi2_5
    5; afrl_nosed at 25 kHz, 1 %, seed 3: 2.8, so its score 30.3 stands
    out though the Bayes factor and c_3 rules refuse it).

    Parameters
    ----------
    stats : (B,) array
        The statistic on each draw (NaN where it could not be computed).
    probability : float

    Returns
    -------
    threshold : float
        ``g chi2.ppf(probability, h)``; +inf with fewer than 2 finite draws
        or no spread.
    g, h : float
        The scale and the degrees of freedom.
    """
    s = np.asarray(stats, float)
    s = s[np.isfinite(s)]
    if s.size < 2:
        return float("inf"), float("nan"), float("nan")
    mean, var = float(s.mean()), float(s.var(ddof=1))
    if not (mean > 0 and var > 0):
        return float("inf"), float("nan"), float("nan")
    g, h = var / (2.0 * mean), 2.0 * mean ** 2 / var
    return float(g * chi2.ppf(probability, h)), g, h


def null_c3_level(draws: int, probability: float = 0.999) -> float:
    """How many of its bootstrap null's deviations (:func:`null_deviation`)
    the one-step ``c_3`` must lie from the null's mean for a false alarm
    rate of ``1 - probability`` with ``draws`` finite draws.

    A value drawn from the draws' own normal law, less their mean, over
    their std, is ``t_{B-1} sqrt(1 + 1/B)``: the level is its two-sided
    ``probability`` quantile (3.85 at B = 24; the normal quantile 3.29
    session 13 used gives 3.8e-3 at B = 24, 3.8 times the nominal 1e-3:
    ``benchmarks/results/finite_magnet.md``, session 14).  +inf with fewer
    than 2 draws.
    """
    if draws < 2:
        return float("inf")
    return float(t_dist.ppf(0.5 + 0.5 * probability, draws - 1) * np.sqrt(1.0 + 1.0 / draws))


SOURCE_NULL_C3 = null_c3_level(SOURCE_NULL_DRAWS)
""":func:`null_c3_level` at :data:`SOURCE_NULL_DRAWS` (3.85; the test
takes it at the draws that did not fail) for the bootstrap to keep a
multipole: the score alone, against its null, passes a point dipole whose
score comes from c_4 (1 % far seed 67, graph: score 25.2 against its
null's 0.999 quantile 18.0, c_3 -1.4 deviations)."""


def null_deviation(value: float, draws: np.ndarray) -> float:
    """``value`` less the mean of its bootstrap ``draws``, over their std
    (NaN-free draws; 0 with fewer than 2 or no spread)."""
    s = np.asarray(draws, float)
    s = s[np.isfinite(s)]
    sd = float(s.std(ddof=1)) if s.size > 1 else 0.0
    return float((value - s.mean()) / sd) if sd > 0 and np.isfinite(value) else 0.0


def null_p(stat: float, g: float, h: float) -> float:
    """The tail probability of ``stat`` under the null :func:`null_threshold`
    matched (``g chi^2_h``; NaN without one): the bootstrap test's p-value."""
    return float(chi2.sf(stat / g, h)) if g > 0 and h > 0 else float("nan")
