"""The batch start's offsets checked against the record after it (``[ukf] offset_states``).

Where the causal filter carries the DC offsets as states from a batch start
(:func:`~magfilter.estimators.offset_states.offset_states_decision`: ``track --method
ukf``'s whole-record run on a record without a pre-trigger), the offsets'
prior is the start's fit's covariance.  At a weak signal that linearised
covariance can be far too narrow (complex_manoeuvre late 0.1 %, seed 3: the
start's offsets 3.4 of the fit's std off at a fit chi2/dof of 0.78): the
filter then learns the offsets only at the rate the narrow prior allows,
and its bands are confidently wrong until it has.

The innovations themselves do not show it: over the first 8-512 samples
after that start the NIS summed is 0.76-0.87 of its degrees of freedom, and
the mean innovation (``(sum e)^T (sum S)^-1 (sum e)``, one degree of freedom
a channel) 0.10-1.41 of its (hard_records.md, session 14): the state takes
up what the offsets' error does to the voltages while the projectile is far.
What the record says about the offsets does: a consistent filter's offsets
at the record's end ``b_1`` differ from the start's ``b_0`` by what the
later data taught it, with covariance ``P_0 - P_1`` (the prior's less the
posterior's), so ``T = d^T (P_0 - P_1)^-1 d``, ``d = b_1 - b_0``, is
chi-square (:func:`offsets_update_stat`; ``d`` is the filter's gains times
its innovations, summed).  Where it fails (:data:`START_CHECK_PROB`), the
offsets' prior is widened by the test's own ``T / dof`` (in variance) and
tested again, until it passes (at most :data:`START_CHECK_ROUNDS` times),
and the filter starts from that prior.

The test reads the whole record after the start: it is the whole-record
run's (the Tracker's :attr:`~magfilter.estimators.ukf.Tracker.lookahead`),
not a running stream's (whose offsets are not states under ``auto``).
"""

from __future__ import annotations

import numpy as np
from numba import njit
from scipy.linalg import eigh
from scipy.stats import chi2

from ..measurement import Observations
from ..models import state_scale
from ..physics import measurement_params
from .offset_states import OFFSET_STATES_WALK, _offsets_predict, _offsets_update
from .ukf import DIPOLE, NO_SOURCE

START_CHECK_PROB = 0.999
"""The test's level: the start's offsets' prior fails where ``T`` exceeds
this quantile of its chi-square (straight_yaw and sand_target late 0.1 %,
offsets and all, seeds 0-2: tails 0.12-0.99; the complex_manoeuvre rows
under 0.90 coverage: 2e-5 and below)."""

START_CHECK_LEARNT = 0.05
"""The test's directions: those of the offsets in which the record took at
least this fraction of the prior's variance (elsewhere ``P_0 - P_1`` is
too small to divide by, and the data say nothing)."""

START_CHECK_ROUNDS = 4
"""At most this many widenings of a failing prior (each by the test's
``T / dof`` on the prior before)."""


@njit(cache=True)
def _offsets_after(params, src, dts, z, mask, y, pa, scale, q_accel, q_dipole, walk, model_error, gate,
                   n_iter) -> None:
    """The filter with the offsets as states over ``z``, ``mask`` (M, C)
    from the prior ``y``, ``pa`` (in place: the posterior at the last
    sample), predict over ``dts`` (none where NaN) and update as
    :func:`~magfilter.estimators.offset_states.offsets_run` does (the conditional
    gate), without its outputs."""
    nc = z.shape[1]
    na = y.shape[0]
    h, jac, si = np.empty(nc), np.empty((nc, 12)), np.empty(12)
    use = np.empty(nc, np.int64)
    rr, ee, w = np.empty(nc), np.empty(nc), np.empty(nc)
    gm, sm, ls, bm = np.empty((na, nc)), np.empty((nc, nc)), np.empty((nc, nc)), np.empty((nc, na))
    yp, xl = np.empty(na), np.empty(na)
    x12, xo = np.empty(12), np.empty(12)
    p12, po, tmp = np.empty((12, 12)), np.empty((12, 12)), np.empty((12, 12))
    rej = np.zeros(nc, np.bool_)
    for k in range(z.shape[0]):
        if dts[k] == dts[k]:
            _offsets_predict(dts[k], q_accel, q_dipole, walk, scale, y, pa, x12, p12, xo, po, tmp)
        for c in range(nc):
            rej[c] = False
        _offsets_update(DIPOLE, params, src, z[k], mask[k], y, pa, scale, model_error, gate, n_iter, True, rej, h,
                        jac, si, use, rr, ee, gm, sm, ls, bm, w, yp, xl)


def offsets_update_stat(d: np.ndarray, p0: np.ndarray, p1: np.ndarray,
                        learnt: float = START_CHECK_LEARNT) -> tuple[float, int]:
    """The offsets' update ``d = b_1 - b_0`` (C,) against its covariance
    ``p0 - p1`` (the prior's less the posterior's), in the directions where
    the data took at least ``learnt`` of the prior's variance (the
    generalised eigenproblem ``(p0 - p1) v = lam p0 v``, ``lam >= learnt``;
    coils of zero prior variance left out): ``T`` and those directions'
    count (0, and ``T`` NaN, where there is none, or where ``d`` or ``p1``
    is not finite)."""
    on = np.diag(p0) > 0.0
    if not on.any() or not (np.all(np.isfinite(d)) and np.all(np.isfinite(p1))):
        return float("nan"), 0       # (also where the check's filter run did not stay finite)
    a, b = p0[np.ix_(on, on)], p1[np.ix_(on, on)]
    lam, v = eigh(0.5 * ((a - b) + (a - b).T), 0.5 * (a + a.T))
    keep = lam >= learnt
    if not keep.any():
        return float("nan"), 0
    u = v[:, keep].T @ d[on]          # (v^T p0 v = I: each component's variance under p0 - p1 is its lam)
    return float(np.sum(u * u / lam[keep])), int(keep.sum())


def offsets_test(shot, fch, k0: int, y0: np.ndarray, pa0: np.ndarray, scale: np.ndarray, q_accel: float,
                 q_dipole: float, walk: float, model_error: float, gate: float, iterations: int) -> dict:
    """:func:`offsets_update_stat` of the filter with the offsets as states
    run from its prior ``y0``, ``pa0`` (scaled by ``scale``, as
    :func:`~magfilter.estimators.offset_states.offsets_filter` runs it) at sample
    ``k0`` to the record's end, on the record's causal whitening from its
    first sample (a Tracker's masks are those of the whole record).

    Returns
    -------
    dict
        ``stat`` (``T``), ``dof``, ``p`` (its chi-square tail; NaN where
        there is no direction to test), ``samples`` (after the start).
    """
    z, mask = Observations(shot.coils, fch).whiten(shot.voltage)
    coils = shot.coils
    params = measurement_params(coils.position, coils.axis, coils.sensitivity / fch.noise)
    dts = np.r_[np.nan, np.diff(shot.time[k0:])]
    y, pa = np.array(y0, float), np.ascontiguousarray(pa0, dtype=float).copy()
    _offsets_after(params, NO_SOURCE, dts, np.ascontiguousarray(z[k0:]), np.ascontiguousarray(mask[k0:]), y, pa,
                   np.asarray(scale, float), float(q_accel), float(q_dipole), float(walk), float(model_error),
                   float(gate), int(iterations))
    stat, dof = offsets_update_stat(y[12:] - np.asarray(y0, float)[12:], np.asarray(pa0)[12:, 12:], pa[12:, 12:])
    return {"stat": stat, "dof": dof, "p": float(chi2.sf(stat, dof)) if dof else float("nan"),
            "samples": int(shot.n_samples - k0)}


def widened_offsets_prior(pa0: np.ndarray, known: np.ndarray, f2: float) -> np.ndarray:
    """The augmented prior covariance ``pa0`` (12 scaled states, then the
    C whitened offsets: :func:`~magfilter.estimators.offset_states.offset_states_prior`)
    with the offsets of the coils ``known`` (C,) bool widened ``f2`` times in
    variance: ``P_bb`` and ``P_xb`` times ``f2``, ``P_xx`` plus ``(f2 - 1)
    P_xb P_bb^-1 P_bx``, so that the state given the offsets is as before and
    only the offsets' spread (and what it moves of the state) is wider.  The
    other coils (no sample in the start's fit: their own prior) are kept."""
    idx = 12 + np.flatnonzero(known)
    out = np.array(pa0, float)
    if idx.size == 0 or f2 <= 1.0:
        return out
    b = out[np.ix_(idx, idx)]
    x = out[:12, idx]
    out[:12, :12] += (f2 - 1.0) * (x @ np.linalg.solve(b, x.T))
    out[np.ix_(idx, idx)] = f2 * b
    out[:12, idx] = f2 * x
    out[idx, :12] = f2 * x.T
    return 0.5 * (out + out.T)


def start_offsets_checked(record, fch, k0: int, init: tuple, y0: np.ndarray, pa0: np.ndarray, info: dict,
                          q_accel: float, q_dipole: float, model_error: float, gate: float, iterations: int
                          ) -> tuple[np.ndarray, dict, str]:
    """The check of the batch start's offsets (the module's docstring) at
    the start ``init`` (record sample ``k0``) on ``record``: where
    :func:`offsets_test` fails at :data:`START_CHECK_PROB`, the offsets'
    prior is widened by its ``T / dof`` (:func:`widened_offsets_prior`) and
    tested again, at most :data:`START_CHECK_ROUNDS` times.

    Returns
    -------
    pa : array
        The prior covariance to start from (``pa0`` where the check passes or is not made).
    figures : dict
        The track's ``start_offsets_check_*`` attrs: the first test's ``T``,
        ``dof``, ``p``, the last one's ``p`` and the widening (std factor; 1
        where none); empty where the check is not made.
    said : str
        The decision in words (the track's ``auto_start_offsets_check``).
    """
    if "init_offsets_cov" not in info:
        return pa0, {}, "not made: the offsets in force are not a batch start's estimates"
    scale = state_scale(init[1])
    known = np.diag(np.asarray(info["init_offsets_cov"], float)) > 0.0

    def test(pa: np.ndarray) -> dict:
        return offsets_test(record, fch, k0, y0, pa, scale, q_accel, q_dipole, OFFSET_STATES_WALK, model_error,
                            gate, iterations)

    level = 1.0 - float(START_CHECK_PROB)
    first = last = test(pa0)
    if not first["dof"]:
        return pa0, {}, (f"not made: the {first['samples']} samples after the start took less than "
                         f"{START_CHECK_LEARNT:g} of the offsets' prior variance in every direction (or the "
                         "check's filter run did not stay finite)")
    said = (f"the offsets' update over the {first['samples']} samples after the start against its covariance, "
            f"T = {first['stat']:.1f} on {first['dof']} directions (chi-square tail p = {first['p']:.2g}, level "
            f"{level:g})")
    pa, f2, rounds = pa0, 1.0, 0
    while last["p"] < level and rounds < START_CHECK_ROUNDS:
        f2 *= max(last["stat"] / last["dof"], 1.0)
        pa = widened_offsets_prior(pa0, known, f2)
        last = test(pa)
        rounds += 1
    figures = {"start_offsets_check_T": first["stat"], "start_offsets_check_dof": first["dof"],
               "start_offsets_check_p": first["p"], "start_offsets_check_p_after": last["p"],
               "start_offsets_widened": float(np.sqrt(f2))}
    if not rounds:
        return pa0, figures, "passed: " + said + "; the start's offsets' prior kept"
    return pa, figures, ("failed: " + said + f"; the offsets' prior widened {np.sqrt(f2):.3g}x in std ({rounds} "
                         f"round(s) of T / dof; then p = {last['p']:.2g}) and the filter run from the start on it "
                         "(the check reads the record after the start: whole-record run only)")
