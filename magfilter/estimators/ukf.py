"""Causal filter on the raw coil voltages (iterated EKF or UKF), and its RTS smoother.

Predict (the process model is linear)::

    x- = F x,   P- = F P F^T + Q          (magfilter.models.dynamics_kernel)

Two measurement updates (``[ukf] update``), on whitened voltages
``z = (V - offset) / sigma`` with ``R = I`` (plus the model-error floor
``(model_error h_c)^2`` of ``[model] model_error``):

- ``iekf`` (default): Gauss-Newton iterated EKF on the analytic Jacobian of
  :func:`magfilter.physics.dipole_measurement` (one compiled call for the
  voltages and their Jacobian).  The posterior mode of
  ``|x - x-|^2_{P-} + |z - h(x)|^2_R`` is found by Gauss-Newton in the
  prior's square-root coordinates (:func:`~.kalman.iekf_update`), at most
  ``[ukf] iterations`` steps (default 1, the EKF: iterating measured no
  better, and worse on the complex manoeuvre at 1 % noise), stopping when a
  step is below 0.01 posterior deviations; the covariance is ``L M^-1 L^T`` from the last linearisation,
  a product form that stays symmetric positive definite (the Joseph form's
  value).  With one step it is the EKF; where the data bring less than the
  prior's information it does not iterate (:data:`ITERATE_INFO`).
- ``ukf``: filterpy's ``UnscentedKalmanFilter`` (van der Merwe scaled sigma
  points), the reference this path is tested against::

    Z_i = h(X_i),  zp = sum Wm_i Z_i,  S = sum Wc_i (Z_i - zp)(Z_i - zp)^T + I
    Pxz = sum Wc_i (X_i - x-)(Z_i - zp)^T,  K = Pxz S^-1,
    x = x- + K (z - zp),  P = P- - K S K^T

The measurement model is the shot's (:func:`~.kalman.source_model`, ``[model]
source``; the track's ``auto_source_model`` says which): the point dipole
over point coils (the fast path), the point dipole over disc coils (the real
dipole kernel at each coil's quadrature points), or a finite body (the exact
cylinder of the shot's ``magnet_length`` and ``magnet_diameter``, or a
multipole with the fixed coefficients ``[model] shape``) through
:func:`magfilter.physics.source_kernel`.

Channels that are missing (NaN) or whose normalised innovation
``|y_c| / sqrt(S_cc)`` at the prior exceeds ``gate`` are left out of that
update and reported.  The state is scaled (:func:`magfilter.models.state_scale`)
so that its components are of order one; covariances are symmetric by
construction and repaired with diagonal jitter if a Cholesky factorisation
fails.

The fast path is a compiled loop over the samples (numba) that chains small
compiled steps (:func:`~.kalman._predict`, :func:`~.kalman._sigma_points`, :func:`~.kalman.ukf_update`,
:func:`~.kalman.iekf_update`) writing into one :data:`~.kalman.Outputs` structure; the
streaming :class:`Tracker` calls the same loop one sample at a time.  The
reference path drives filterpy's own class one sample at a time
(``backend = "filterpy"``, plain UKF).

The filters start as soon as the data determine the state (``[seed] start
= "batch"``, :class:`~.trajectory.BatchStart`): a short Gauss-Newton solve of the
trajectory over the samples so far, accepted once its chi-square-scaled
posterior puts the position std below ``[seed] start_position_std``; the
filter then starts after the window with that mean and covariance (causal:
only past samples).  The pointwise seed
(:func:`~magfilter.estimators.seed.initial_state`) is the fallback
(``init_source`` and ``auto_init`` say which started it).  A filter whose
innovations leave their chi-square bound is seeded again later by the same
batch start over a window from there (:func:`~.trajectory.filter_shot`,
``auto_recoveries``).

The RTS smoother uses each step's own F and Q (filterpy 2.0.0's
``rts_smoother`` ignores its ``Qs`` argument, filterpy issue #287).  The
first RTS pass runs from the filter's seed, and the samples before the seed
are filled in by a filter run backward (:func:`~.trajectory.extend_backward`); with
``[ukf] smoother_passes = p > 1`` (default 3) that trajectory is then
refined by ``p - 1`` Gauss-Newton passes over the whole trajectory from a
diffuse prior (:func:`~.trajectory.trajectory_smooth`, an iterated smoother), which
counts every sample once and conditions every estimate on the whole
record.

The code: the filter's kernels and :func:`~.kalman.run_filter` are in
:mod:`magfilter.estimators.kalman`; the batch start, the whole-trajectory
smoother with its rules and the whole-record filter
(:func:`~.trajectory.filter_shot`) in :mod:`magfilter.estimators.trajectory`;
the causal start check in :mod:`magfilter.estimators.offset_states`.  This
module is the estimator behind the interface (:func:`track`) and its causal
path, the running :class:`Tracker` (also ``magfilter stream``'s).
"""

from __future__ import annotations

import sys
import types
import warnings
from dataclasses import dataclass

import numpy as np
from numba import njit
from scipy.stats import chi2

from .. import kernel_cache
from ..config import Config, as_config
from ..data import Shot, Track
from ..health import channels_of
from ..measurement import Observations
from ..models import state_scale
from ..physics import SHAPE_ORDERS, Measurement, dipole_measurement, measurement_params
from ..preprocess import analyse_channels
from .causal_kernel import borrowed, cv_predict, new_state, state_views, take, views, watch_push, watch_run, whiten_one
from .common import make_track
from .filter_kernels import DIPOLE, FilterRun, Source, chol_repair, cholesky, forward, forward_rows, measure
from .kalman import (
    UPDATES,
    Work,
    consider_path,
    consider_predict,
    consider_run,
    consider_update,
    consider_update_sqrt,
    filter_options,
    gate_outliers,
    iekf_update,
    merwe_weights,
    normal_equations,
    run_filter,
    ukf_update,
    whitened_hl,
)
from .offset_states import (
    CausalStartCheck,
    offset_states_decision,
    offset_states_prior,
    offset_states_update_said,
    offsets_block,
    offsets_filter,
    reseed_states_said,
    start_offsets_checked,
)
from .seed import initial_state
from .smoothing import rts_smooth
from .trajectory import (
    RECOVER_PROB,
    BatchStart,
    after_signal,
    consider_start,
    divergence_flags,
    extend_backward,
    far_field_said,
    filter_shot,
    innovation_loglik,
    offset_noise_said,
    passes_from,
    pointwise_why,
    rest_cut,
    seen_samples,
    start_offsets,
    stop_q_dipole,
    stops_inside,
    trajectory_smooth,
    window_divergence,
)

NAME = "ukf"


SLOWING = 0.1
"""Fraction of its entry speed that rts's first RTS pass must lose by the
exit plane for ``[ukf] q_dipole_select = "slowing"`` to walk q_dipole
(:func:`slows_inside`): sand_target loses ~35 % (760 -> 498 m/s)."""


def slows_inside(shot: Shot, run: FilterRun, q_accel: float, q_dipole: float) -> bool:
    """Whether the RTS pass of ``run`` crosses the exit plane and its speed
    along x there is more than :data:`SLOWING` below that at the entry
    crossing (or, where the filter starts inside the target, at its first
    sample there): a projectile slowing in the target,
    where a loose moment trades its magnitude for the speed as near rest
    (:func:`~.trajectory.stop_q_dipole`; measured on sand_target late 1 %,
    hard_records_notes.md session 16)."""
    from .. import mechanics as mech

    if shot.entry_x is None or shot.exit_x is None:
        return False
    xs = rts_smooth(run, shot.time, q_accel, q_dipole, covariance=False)[0]
    valid = run.processed & np.all(np.isfinite(xs), axis=1)
    ent = mech.crossings(xs[:, 0], valid, shot.entry_x)
    ext = mech.crossings(xs[:, 0], valid, shot.exit_x)
    inside = np.flatnonzero(valid & (xs[:, 0] > shot.entry_x) & (xs[:, 0] < shot.exit_x))
    # a late start's filter may start inside the target: its first sample there stands for the entry
    k_in = int(ent[0]) if ent.size else int(inside[0]) if inside.size else -1
    if k_in < 0 or ext.size == 0 or ext[0] <= k_in:
        return False
    v_in, v_out = abs(float(xs[k_in, 3])), abs(float(xs[int(ext[0]), 3]))
    return bool(v_out < (1.0 - SLOWING) * v_in)


def q_dipole_kept_why(cfg: Config) -> str:
    """Why rts keeps the configured ``[model] q_dipole`` (the words after
    ``q_dipole_select = ...`` in ``auto_q_dipole``, "" where
    ``[ukf] q_dipole_select`` is ``"fixed"``) until :func:`~.trajectory.stop_q_dipole`
    walks it.

    Parameters
    ----------
    cfg : Config

    Returns
    -------
    str
    """
    select = cfg.ukf.q_dipole_select
    if select not in ("auto", "slowing"):
        return ""
    if cfg.model.estimate_noise:
        return ": not walked, [model] estimate_noise chose it"
    if select == "slowing":
        return ": the first RTS pass neither stops nor slows inside the target"
    return ": the first RTS pass does not stop inside the target"


def shape_unknowns(shot: Shot, cfg: Config, source: Measurement | None) -> tuple[Measurement | None, bool]:
    """Whether rts's smoother takes the multipole's shape coefficients as
    unknowns (:func:`~.trajectory.trajectory_smooth`'s ``shape``, ``shape_test``):
    ``[model] source = "multipole"`` without ``[model] shape`` estimates
    them; ``"auto"`` on a shot without a magnet size (and no ``[model]
    shape``) lets the score test at the dipole's solution decide; else none.
    The coils are ``source``'s (disc-averaged where the shot gives their
    radius), else point coils."""
    name = cfg.model.source
    if len(cfg.model.shape) or name not in ("multipole", "auto") or (name == "auto" and shot.magnet is not None):
        return None, False
    if source is None:
        co = shot.coils
        source = Measurement(co.position, co.axis, co.sensitivity, "dipole", None, None, 1)
    return source, name == "auto"


def causal(shot: Shot, cfg: Config) -> bool:
    """Whether ``ukf`` runs the causal :class:`Tracker` procedure on this
    shot (see :func:`track`): no prior, no ``[model] estimate_noise``, and
    the point dipole over point coils."""
    point = (shot.coils.radius is None and shot.magnet is None and cfg.model.source in ("auto", "dipole")
             and not cfg.model.shape)
    return shot.prior is None and not cfg.model.estimate_noise and point


def _whole_record_consider(run: FilterRun, shot: Shot, ch, cfg: Config, info: dict) -> np.ndarray:
    """The whole-record ukf path's published covariances (:func:`track`: a
    shot with a prior, ``[model] estimate_noise``, a finite source): the
    run's, with the offsets' consider term added (:func:`~.kalman.consider_path`,
    as fixedlag's) unless ``[ukf] consider_offsets = "start"``; ``info``
    gets ``auto_consider_offsets`` saying whether it was."""
    cons = None
    if cfg.ukf.consider_offsets != "start":
        cons = consider_path(run, shot, ch.with_offset_noise(), float(cfg.model.model_error))
    if cons is None:
        info["auto_consider_offsets"] = ("not applied: " + ("[ukf] consider_offsets = start"
                                                            if cfg.ukf.consider_offsets == "start" else
                                                            "no offsets' std in force"))
        return run.p
    sens, sig2 = cons
    p = run.p.copy()
    p[run.k0:] += np.einsum("nic,c,njc->nij", sens, sig2, sens)
    info["auto_consider_offsets"] = ("every offsets' estimate's error in the published covariances "
                                     "(consider_path, whole record)")
    return p


def track(shot: Shot, config: Config | dict | None = None, progress: bool = False, method: str = "ukf", ch=None,
          ch_info: dict | None = None) -> Track:
    """Causal filter (``method="ukf"``, the configured update) or filter + RTS smoother (``"rts"``).

    ``ukf`` is :func:`causal_run` (the streaming :class:`Tracker`'s seed,
    masks and recovery, so that ``magfilter stream`` equals it), except for a
    shot with a prior or with ``[model] estimate_noise`` (whole-record
    decisions) or one whose source model is not the point dipole over point
    coils (the Tracker has only that); ``auto_start`` says which.  ``rts`` keeps the whole-record
    seed and channel analysis of :func:`~.trajectory.filter_shot` (it is offline), with
    the channels ``ch`` (and what decided them, ``ch_info``) the caller
    hands down (:mod:`magfilter.estimators.offsets`)."""
    cfg = as_config(config)
    ch_arg = ch
    if method == "ukf" and causal(shot, cfg):
        # the causal filter is the stream's procedure (Tracker), run over the record
        run, tracker = causal_run(shot, cfg)
        qa, qd, ch = float(cfg.model.q_accel), float(cfg.model.q_dipole), tracker._ch
    else:
        # (the batch start's part of the consider term only where the track publishes the term)
        run, qa, qd, ch = filter_shot(shot, cfg, progress, ch, ch_info,
                                      consider=method == "ukf" and cfg.ukf.consider_offsets != "start")
        if method == "rts":
            walk = cfg.ukf.q_dipole_select in ("auto", "slowing")
            qinfo = {"auto_q_dipole": f"{qd:.3g} A^2 m^4/s^3 (q_dipole_select = {cfg.ukf.q_dipole_select}"
                                      + q_dipole_kept_why(cfg) + ")"}
            # with estimate_noise every candidate would estimate q again: the walk is its own choice of q
            why, stop = None, False
            if walk and not cfg.model.estimate_noise:
                stop = stops_inside(shot, run, qa, qd)
                why = ("the track stops inside the target" if stop
                       else "the track slows inside the target"
                       if cfg.ukf.q_dipole_select == "slowing" and slows_inside(shot, run, qa, qd) else None)
            if why is not None:
                # near rest a loose moment trades its magnitude for the speed: q_dipole by the likelihood
                configured = (qd, innovation_loglik(run, seen_samples(shot, ch.with_offset_noise()),
                                                    float(cfg.ukf.gate)))
                q, qinfo, chosen = stop_q_dipole(shot, cfg, ch_arg, ch_info, configured, why,
                                                 plateau=stop and cfg.ukf.stop_walk == "plateau")
                if chosen is not None:
                    # the walk's own filter run at the chosen value (not run again)
                    cfg = cfg.replace(model={"q_dipole": q})
                    run, qa, qd, ch = chosen
        if method == "ukf":
            run.info["auto_start"] = ("whole record: " + ("the shot's prior" if shot.prior is not None
                                                         else "estimate_noise needs the whole record"
                                                         if cfg.model.estimate_noise
                                                         else "the source model (finite magnet or disc coils) "
                                                              "is not in the streaming Tracker"))
    valid = run.processed
    extra: dict = {}
    if method == "rts":
        x, p = rts_smooth(run, shot.time, qa, qd)
        passes = int(cfg.ukf.smoother_passes)
        chain_run, tail = run, None
        if shot.prior is None:
            down_to, said_from = passes_from(ch, cfg)
            x, p, back, extra = extend_backward(shot, ch, x, p, run.k0, qa, qd, cfg, run.source, down_to=down_to)
            extra["auto_smoother_from"] = said_from
            valid = valid | back
            first = int(np.argmax(valid)) if valid.any() else run.k0
            if passes > 1 and np.all(np.isfinite(x[first:])):
                # iterated smoother: Gauss-Newton on the whole trajectory, from a diffuse prior
                rest_model = cfg.ukf.smoother_rest
                rest, extra["auto_smoother_rest"] = (rest_cut(shot, x, p, valid, model=rest_model)
                                                     if rest_model in ("cut", "hold")
                                                     else (None, "all samples kept ([ukf] smoother_rest = keep)"))
                if rest is not None and rest <= first + 1:
                    rest, extra["auto_smoother_rest"] = None, (f"all samples kept (the rest cut, sample {rest}, "
                                                               f"is not after the passes' first sample {first})")
                shape, test = shape_unknowns(shot, cfg, run.source)
                x_rts, p_rts = x, p
                x, p, again = trajectory_smooth(shot, ch, x, first, qa, qd, cfg, run.source, passes - 1, p,
                                                offsets=cfg.ukf.smoother_offsets == "variables", shape=shape,
                                                shape_test=test, rest=rest, rest_model=rest_model,
                                                converge=True if down_to is None else "always",
                                                passes_said=extra)
                if again is not None:
                    chain_run = again
                    extra.update(again.info)
                    valid = again.processed.copy()
                    signal_end = extra.pop("smoother_signal_end", None)
                    cut_said = extra.pop("smoother_signal_cut", None)
                    x, p, extra["auto_smoother_after_signal"] = after_signal(x, p, x_rts, p_rts, signal_end, rest)
                    if cut_said is not None:
                        extra["auto_smoother_after_signal"] += f" ({cut_said})"
                    if signal_end is not None:
                        # the mechanics' chain: the first RTS pass's from the cut on (after_signal's samples)
                        tail = (x_rts, p_rts, signal_end, x.shape[0] if rest is None else max(int(rest), signal_end))
                if rest is not None and rest_model == "cut":
                    # the samples left out at rest are the motion model's prediction alone (its position
                    # std grows to ~1 m in 15 ms): not the data's estimate, as in the graph's track
                    valid = valid.copy()
                    valid[rest:] = False
                if shape is not None and not test and "smoother_shape_passes" in extra:
                    extra["auto_source_model"] = ("multipole ([model] source without [model] shape: c_"
                                                  + ", c_".join(map(str, SHAPE_ORDERS))
                                                  + " estimated by the smoother, the filter's pass a dipole)")
                elif shape is not None and "smoother_shape_passes" not in extra:
                    # reached without the test's words only where no pass was kept (again is None):
                    # passes stopped at their cap keep their last (trajectory.passes_converged), and the
                    # test's words then stand beside auto_smoother_passes' "not converged ... the cap"
                    extra.setdefault("auto_source_model", "dipole (no pass of the smoother lowered the cost: the "
                                                          "filter's dipole solution kept)")
            if down_to is not None:
                # the samples before the trigger held the passes' offsets and trajectory: published from it on
                valid = valid.copy()
                valid[:max(int(ch.trigger), 0)] = False
        else:
            for _ in range(passes - 1):
                # with the shot's prior: re-linearise every update about the smoothed trajectory
                again = run_filter(shot, qa, qd, (run.k0, run.x_prior[run.k0], run.p_prior[run.k0]), ch,
                                   **filter_options(cfg), linearise_at=x, source=run.source)
                x, p = rts_smooth(again, shot.time, qa, qd)
        extra["smoother_passes"] = passes
    else:
        x, p = run.x, run.p
        if not causal(shot, cfg):
            p = _whole_record_consider(run, shot, ch, cfg, extra)
    div = divergence_flags(run, int(cfg.ukf.divergence_window))
    rejected = run.rejected.sum(axis=0)
    info = dict(run.info)
    info.update({"update": filter_options(cfg)["update"],
                 "mean_evaluations": (float(np.mean(run.iterations[run.processed]))
                                      if run.processed.any() and run.iterations is not None else float("nan"))})
    info.update({"q_accel": qa, "q_dipole": qd, "covariance_repairs": run.repairs,
                 "diverging_samples": int(div.sum()), "diverged": bool(div.any()),
                 "channels_gated": ",".join(f"{shot.coils.name[c]}:{int(rejected[c])}"
                                            for c in np.flatnonzero(rejected)),
                 "mean_nis_per_channel": float(np.nansum(run.nis) / max(np.sum(run.n_used), 1))})
    if div.any():
        warnings.warn(f"{shot.source}: the filter's innovations left their chi-square bounds on "
                      f"{int(div.sum())} samples (flagged in the track's diverging_samples)", stacklevel=2)
    info.update(extra)
    tr = make_track(shot, method, x, p, valid, info, ch)
    if method == "rts":
        from ..mechanics import attach, rts_chain, with_tail

        chain = rts_chain(chain_run, shot.time, tr.state, tr.covariance)
        if tail is not None:
            # the passes' gains with the first pass's spliced covariances were no covariance (sand_target
            # late 1 %, true offsets: the speeds' correlation down to -0.971, the mechanics refused)
            x_rts, p_rts, end, stop = tail
            chain = with_tail(chain, rts_chain(run, shot.time, x_rts, p_rts), end, stop)
        attach(tr, shot, chain)
        tr.info.update(qinfo)
    return tr


@dataclass
class Estimate:
    """One causal estimate: state (12,), covariance (12, 12), and whether the
    filter is running yet (False while it waits for the signal to rise);
    ``index`` is the sample's index in the stream, ``rejected`` (C,) the
    channels the gate left out."""

    time: float
    state: np.ndarray
    covariance: np.ndarray
    valid: bool
    nis: float = float("nan")
    channels_used: int = 0
    index: int = -1
    rejected: np.ndarray | None = None


def _inline_copy(kernel, scope: dict | None = None):
    """A compiled kernel's own Python source compiled again to be inlined
    into the compiled function that calls it (numba's IR inlining,
    ``inline="always"``): the same statements, so the same arithmetic (no
    fastmath), without the call, whose cost is mostly taking and letting go
    of a reference to each array argument (tens of them with a
    :data:`~.kalman.Work` or :data:`Source`).  Its global names are looked up in
    ``scope`` (default: its own module's), so that the kernels it calls can
    be inlined copies too.  Not cached on its own: it is compiled only as a
    part of its caller (cached with it).  The inlined statements take the
    caller's compile options (``error_model`` among them): a caller of
    kernels compiled with ``error_model="numpy"`` must be compiled so too.

    Parameters
    ----------
    kernel : numba dispatcher
    scope : dict, optional

    Returns
    -------
    numba dispatcher
    """
    f = kernel.py_func
    g = f.__globals__ if scope is None else scope
    return njit(cache=False, fastmath=False, error_model="numpy", inline="always")(
        types.FunctionType(f.__code__, g, f.__name__, f.__defaults__, f.__closure__))


def _inline_kernels(kernels: tuple) -> dict:
    """Inlined copies (:func:`_inline_copy`) of ``kernels``, each compiled
    against its *own* module's global names (whatever module defines it),
    with every name there that refers to one of ``kernels`` bound to that
    kernel's inlined copy instead: so a copy's calls to the others are
    inlined too, and each copy reads the constants and helpers its module
    gives it.  The copies are compiled when their caller first is, by then
    every scope holds every copy.

    :func:`causal_block` calls the copies of the iterated update, its
    per-sample kernels (and physics' ``dipole_measurement``) and of
    :func:`~magfilter.estimators.causal_kernel.whiten_one`, ``cv_predict``
    and ``watch_push``: inlining them into the running step took about
    1.1 us a sample off its ~8.5 us at 100 kHz, 30 coils, results equal to
    the bit (benchmarks/results/stream.md, session 15).  :func:`causal_block`
    is compiled with ``error_model="numpy"``, as the update's kernels are;
    of the inlined ones compiled without it, ``watch_push`` divides by
    nothing and ``whiten_one``'s one division, by a channel's noise, now
    gives inf where the noise is 0 (the channel masked, as
    :meth:`Observations.whiten` does) instead of raising
    ``ZeroDivisionError``; causal_block's own divisions are by at least 1
    and by the (positive) state scale.

    Parameters
    ----------
    kernels : tuple of numba dispatchers

    Returns
    -------
    dict
        Each kernel (the dispatcher) to its inlined copy.
    """
    scopes = [dict(k.py_func.__globals__) for k in kernels]
    copies = {id(k): _inline_copy(k, g) for k, g in zip(kernels, scopes)}
    for g in scopes:
        g.update({name: copies[id(f)] for name, f in g.items() if id(f) in copies})
    return {k: copies[id(k)] for k in kernels}


_INLINED = _inline_kernels((dipole_measurement, measure, whitened_hl, normal_equations, cholesky, chol_repair,
                            forward, forward_rows, gate_outliers, iekf_update, whiten_one, cv_predict,
                            watch_push))
"""The inlined copies :func:`causal_block` calls (:func:`_inline_kernels`)."""
_iekf_update_inline = _INLINED[iekf_update]
_whiten_one_inline = _INLINED[whiten_one]
_cv_predict_inline = _INLINED[cv_predict]
_watch_push_inline = _INLINED[watch_push]


@njit(cache=True)
def causal_step(dt: float, v: np.ndarray, armed: bool, fbuf: np.ndarray, ibuf: np.ndarray, xb: np.ndarray,
                pb: np.ndarray, rb: np.ndarray, row: int, csens: np.ndarray, csig2: np.ndarray,
                con: bool) -> tuple[float, int, int, bool]:
    """One sample of the running causal filter (point dipole, point coils),
    :meth:`Tracker.step`'s one compiled call (:func:`causal_block` over this
    one sample, so that step and block are the same code): whitening and masks
    (:func:`~magfilter.estimators.causal_kernel.whiten_one`), predict and
    measurement update (the body of :func:`~.kalman._run` for one sample), the
    posterior in SI units, and the divergence watch
    (:func:`~magfilter.estimators.causal_kernel.watch_push`).

    Parameters
    ----------
    dt : float
        Time since the previous sample, s.
    v : (C,) float64
        The sample's voltages, V.
    armed : bool
        Whether a divergence may be flagged (the Tracker is not already
        seeking a re-seed and has recoveries left).
    fbuf, ibuf
        The state of :func:`~magfilter.estimators.causal_kernel.new_state`, updated in
        place: the Observations' running extremes, last samples and clipped
        counts, the posterior, the watch's rings; and the scratch.
    xb, pb, rb : (B, 12), (B, 12, 12), (B, C) bool
        Output blocks: row ``row`` receives the posterior mean and
        covariance (SI) and the channels the gate left out.
    row : int
    csens, csig2, con
        The offsets' consider term (:func:`causal_block`).

    Returns
    -------
    nis : float
    used : int
        Channels in the update.
    repairs : int
        Covariance repairs.
    diverged : bool
        The trailing NIS window left its bound.
    """
    nisb = np.empty(1)
    usedb = np.empty(1, np.int64)
    _, rep, div = causal_block(np.full(1, dt), 0.0, v.reshape((1, v.shape[0])), armed, fbuf, ibuf, xb, pb, rb, nisb,
                               usedb, row, csens, csig2, con)
    return nisb[0], usedb[0], rep, div


@njit(cache=True)
def _carve(fbuf: np.ndarray, ibuf: np.ndarray):
    """The named views of :func:`causal_step`'s buffers (state, the kernel's
    :data:`~.kalman.Work` space and the step's own scratch) and a mask buffer: made
    once per call of :func:`causal_step`, or once per block
    (:func:`causal_block`)."""
    n, s = np.int64(12), np.int64(25)          # not literals: take compiles once
    st, at = state_views(fbuf, ibuf)
    nc = st.offset.shape[0]
    flo, at = take(fbuf, at, n * n)
    fum, at = take(fbuf, at, n * n)
    fmm, at = take(fbuf, at, n * n)
    ff, at = take(fbuf, at, n * n)
    fq, at = take(fbuf, at, n * n)
    fpp, at = take(fbuf, at, n * n)
    fpo, at = take(fbuf, at, n * n)
    xp, at = take(fbuf, at, n)
    xo, at = take(fbuf, at, n)
    ftmp, at = take(fbuf, at, n * n)
    h, at = take(fbuf, at, nc)
    fjac, at = take(fbuf, at, nc * n)
    fat, at = take(fbuf, at, n * nc)
    r, at = take(fbuf, at, nc)
    rw, at = take(fbuf, at, nc)
    si, at = take(fbuf, at, n)
    xi, at = take(fbuf, at, n)
    u, at = take(fbuf, at, n)
    u_prev, at = take(fbuf, at, n)
    b, at = take(fbuf, at, n)
    g, at = take(fbuf, at, n)
    fsig, at = take(fbuf, at, s * n)
    fsig_si, at = take(fbuf, at, s * n)
    fhz, at = take(fbuf, at, s * nc)
    fhu, at = take(fbuf, at, s * nc)
    fzw, at = take(fbuf, at, s * nc)
    fxw, at = take(fbuf, at, s * n)
    fls, at = take(fbuf, at, nc * nc)
    fjt, at = take(fbuf, at, n * nc)
    z, at = take(fbuf, at, nc)
    use = ibuf[ibuf.shape[0] - nc:]
    ws = Work(flo.reshape((n, n)), fum.reshape((n, n)), fmm.reshape((n, n)), h, fjac.reshape((nc, n)),
              fat.reshape((n, nc)), r, rw, use, si, xi, u, u_prev, b, g, fsig.reshape((s, n)),
              fsig_si.reshape((s, n)), fhz.reshape((s, nc)), fhu.reshape((s, nc)), fzw.reshape((s, nc)),
              fxw.reshape((s, n)), fls.reshape((nc, nc)), fjt.reshape((n, nc)))
    e0 = fbuf[:0]
    src = Source(np.int64(0), e0.reshape((1, 0)), e0.reshape((0, 1, 3)), e0.reshape((0, 1)), e0.reshape((0, 3)),
                 e0, e0.reshape((1, 0, 0)), e0, e0.reshape((0, 12)))
    return ((st, ws, src, ff.reshape((n, n)), fq.reshape((n, n)), fpp.reshape((n, n)), fpo.reshape((n, n)), xp, xo,
             ftmp.reshape((n, n)), z, ibuf[3], ibuf[4]), np.zeros(nc, np.bool_))


@njit(cache=True, error_model="numpy")   # the inlined kernels' own (_inline_copy)
def causal_block(times: np.ndarray, t_prev: float, v: np.ndarray, armed: bool, fbuf: np.ndarray, ibuf: np.ndarray,
                 xb: np.ndarray, pb: np.ndarray, rb: np.ndarray, nisb: np.ndarray, usedb: np.ndarray,
                 row0: int, csens: np.ndarray, csig2: np.ndarray, con: bool) -> tuple[int, int, bool]:
    """The running causal filter over a block of samples in one call
    (:meth:`Tracker.step_block`; :func:`causal_step` is this over one
    sample, so the two are the same code): sample ``i`` (time ``times[i]``,
    time step from the previous sample's, ``t_prev`` for the first;
    voltages ``v[i]``) writes row ``row0 + i`` of the output
    blocks ``xb``, ``pb``, ``rb`` and its NIS and channels used into
    ``nisb[i]``, ``usedb[i]``.  The buffers' views are made once for the
    block and the sample's work is written out in the loop (a call per
    sample with the views as arguments costs about a microsecond).  Stops
    after the first sample whose divergence watch fires (the Tracker then
    seeks a re-seed, in Python).

    With ``con`` the published covariances (``pb``, not the filter's own)
    carry the offsets' consider term (:meth:`Tracker._consider`): the
    sensitivity ``csens`` (12, C, SI per whitened offset unit; updated in
    place, the last sample's on return) through each sample's transition and
    update (:func:`~.kalman.consider_update`; an iterated update's through its own
    factors, :func:`~.kalman.consider_update_sqrt`), on the channels the update used (the
    whitening's usable mask less the gated channels; none where it made no
    update) with its own Jacobian and ``R`` (the iterated update's last
    linearisation: at the prior mean with ``iterations = 1``; the plain
    UKF's at the prior mean), and ``S diag(csig2) S^T`` added.  With
    ``iterations = 1`` (the default) this is :func:`~.kalman.consider_run` over the
    same samples, to rounding; with more, the running step uses the
    iterated update's last linearisation where the start's backlog
    (:meth:`Tracker._consider`) and fixedlag's :func:`~.kalman.consider_path` use the
    prior mean.  Without ``con`` its scratch is zero-size (``csens`` and
    ``csig2`` are then unused: :meth:`Tracker._consider_args` passes
    zero-size arrays).

    Returns
    -------
    done : int
        Samples processed (all of them unless the watch fired).
    repairs : int
        Covariance repairs over those samples.
    diverged : bool
        Whether the last processed sample's watch fired.
    """
    # the buffers and rows as views that hold no reference (borrowed: the caller holds them for the call)
    views_, mask = _carve(borrowed(fbuf), borrowed(ibuf))
    st, ws, src, _fm, _qm, pp, po, xp, xo, tmp, z, update, n_iter = views_
    times, v, xb, pb, rb, nisb, usedb = (borrowed(times), borrowed(v), borrowed(xb), borrowed(pb), borrowed(rb),
                                         borrowed(nisb), borrowed(usedb))
    n = 12
    nc = st.offset.shape[0]
    q_accel, q_dipole, model_error, gate, spread = st.consts[0], st.consts[1], st.consts[2], st.consts[3], \
        st.consts[4]
    x, p, scale = st.x, st.p, st.scale
    rep = 0
    # the consider term's scratch: zero-size without the term (the same types either way)
    cc, ck = (nc, 12) if con else (0, 0)
    cs = csens.copy()
    ct, hu, hw, kt = np.empty((12, cc)), np.empty((cc, 12)), np.empty((cc, 12)), np.empty((cc, 12))
    kh, add, idx = np.empty((ck, ck)), np.empty((ck, ck)), np.empty(cc, np.int64)
    jac, use, rw = ws.jac, ws.use, ws.rw
    for i0 in range(times.shape[0]):
        row = row0 + i0
        _whiten_one_inline(v[i0], st.offset, st.noise, st.whole, st.hi, st.lo, st.last, st.clipped, z, mask)
        dt = times[i0] - (t_prev if i0 == 0 else times[i0 - 1])
        _cv_predict_inline(dt, q_accel, q_dipole, scale, x, p, xp, pp, tmp)
        rej = rb[row]
        for c in range(nc):
            rej[c] = False
        if update == 1:
            nis, m, _ll, r = ukf_update(DIPOLE, st.params, src, z, mask, xp, pp, scale, model_error, gate,
                                        st.wm, st.wc, spread, xo, po, rej, ws)
        else:
            nis, m, _ll, _ev, r = _iekf_update_inline(DIPOLE, st.params, src, z, mask, xp, pp, scale, model_error,
                                                      gate, n_iter, xp, xo, po, rej, ws, True)
        x_si = xb[row]
        p_si = pb[row]
        for i in range(n):
            x[i] = xo[i]
            x_si[i] = xo[i] * scale[i]
        for i in range(n):
            for j in range(n):
                p[i, j] = po[i, j]
                p_si[i, j] = po[i, j] * (scale[i] * scale[j])
        nisb[i0] = nis
        usedb[i0] = m
        rep += r
        if con:
            consider_predict(dt, cs)
            nu = 0
            if update != 1 and m > 0 and nis == nis:
                # the iterated update: through its own factors L, U and A (no gain formed)
                consider_update_sqrt(cs, ct, ws.lo, ws.um, ws.at, rw, use, m, scale, p_si, csig2)
                nu = -1
            elif m > 0 and nis == nis:
                if update == 1:         # the plain UKF: its Jacobian at the prior mean
                    measure(DIPOLE, xp, scale, st.params, src, ws.si, ws.h, jac)
                for a in range(m):
                    col = use[a]
                    idx[a] = col
                    if update == 1:
                        w = 1.0 / (1.0 + (model_error * ws.h[col]) ** 2)
                    else:
                        w = rw[a] * rw[a]
                    for j in range(n):
                        hu[a, j] = jac[col, j] / scale[j]
                        hw[a, j] = w * hu[a, j]
                nu = m
            if nu >= 0:
                cs, ct = consider_update(cs, ct, hu, hw, kt, kh, add, idx, nu, p_si, csig2)
        if _watch_push_inline(nis, float(m), st.ring_nis, st.ring_dof, st.ring_ok, st.count, armed, st.bound):
            if con:
                csens[...] = cs
            return i0 + 1, rep, True
    if con:
        csens[...] = cs
    return times.shape[0], rep, False


@dataclass
class Estimates:
    """A run of causal estimates as arrays (:meth:`Tracker.step_block`): the
    fields of :class:`Estimate`, one row per estimate, in the order
    :meth:`Tracker.step` would have returned them."""

    time: np.ndarray
    state: np.ndarray
    covariance: np.ndarray
    valid: np.ndarray
    nis: np.ndarray
    channels_used: np.ndarray
    index: np.ndarray
    rejected: np.ndarray

    def __len__(self) -> int:
        return int(self.time.shape[0])

    def take(self, rows: slice | np.ndarray) -> Estimates:
        """The estimates of ``rows`` (a slice, a boolean mask or indices), every field alike.

        Parameters
        ----------
        rows : slice or (n,) bool array or array of int
            Which rows to keep, as numpy indexing reads them.

        Returns
        -------
        Estimates
            Views of these arrays for a slice, copies otherwise.
        """
        return Estimates(self.time[rows], self.state[rows], self.covariance[rows], self.valid[rows],
                         self.nis[rows], self.channels_used[rows], self.index[rows], self.rejected[rows])

    def listed(self) -> list[Estimate]:
        """The rows as a list of :class:`Estimate` (what :meth:`Tracker.step` returns); state,
        covariance and gated channels are views of these arrays."""
        return [Estimate(float(self.time[i]), self.state[i], self.covariance[i], bool(self.valid[i]),
                         float(self.nis[i]), int(self.channels_used[i]), int(self.index[i]), self.rejected[i])
                for i in range(len(self))]

    @classmethod
    def of(cls, ests: list[Estimate], c: int) -> Estimates:
        """The arrays of a list of :class:`Estimate` (``c`` channels)."""
        n = len(ests)
        if n == 0:
            return cls(np.empty(0), np.empty((0, 12)), np.empty((0, 12, 12)), np.empty(0, bool), np.empty(0),
                       np.empty(0, np.int64), np.empty(0, np.int64), np.empty((0, c), bool))
        return cls(np.array([e.time for e in ests], float), np.array([e.state for e in ests], float),
                   np.array([e.covariance for e in ests], float), np.array([e.valid for e in ests], bool),
                   np.array([e.nis for e in ests], float), np.array([e.channels_used for e in ests], np.int64),
                   np.array([e.index for e in ests], np.int64),
                   np.array([np.zeros(c, bool) if e.rejected is None else e.rejected for e in ests], bool))

    @classmethod
    def join(cls, parts: list[Estimates], c: int) -> Estimates:
        """The parts one after the other."""
        parts = [q for q in parts if len(q)]
        if len(parts) == 1:
            return parts[0]
        if not parts:
            return cls.of([], c)
        return cls(*(np.concatenate([getattr(q, f) for q in parts]) for f in
                     ("time", "state", "covariance", "valid", "nis", "channels_used", "index", "rejected")))


BLOCK = 256
"""Rows of the output blocks (posterior means, covariances, gated channels)
the running :class:`Tracker` allocates at a time; each estimate's arrays are
views of one row."""

ROWS = 1024
"""Rows of the chunks :meth:`Tracker.step_block` hands its running
estimates out of (views of the next free rows: no allocation per call)."""


def _refs(arrays: tuple) -> list[int]:
    """``sys.getrefcount`` of each of ``arrays`` (a tuple that holds them),
    as :meth:`Tracker._rows` reads it of a chunk's arrays.

    Parameters
    ----------
    arrays : tuple of numpy.ndarray

    Returns
    -------
    list of int
    """
    return [sys.getrefcount(a) for a in arrays]


def _free_refs() -> int | None:
    """The count :func:`_refs` gives an array nothing but its tuple holds,
    measured on fresh arrays held so (the way a :class:`Tracker` holds its
    chunks), or None where the count does not tell a held array from a free
    one on this interpreter: unless the count is the same for both arrays, a
    view of one (and a view of that view: numpy's views hold the array that
    owns the memory) raises it by one each and letting them go brings it
    back, no chunk is ever taken again.  The counts are an implementation's
    (CPython's borrowed references, free-threaded builds), hence measured
    here, not assumed; where one under-counted, a chunk still held would be
    handed out again.

    Returns
    -------
    int or None
    """
    held = (np.empty(2), np.empty(2))
    free = _refs(held)
    one = held[1][:1]
    two = one[:1]
    seen = [_refs(held)]
    del two
    seen.append(_refs(held))
    del one
    seen.append(_refs(held))
    f = free[0]
    return f if free == [f, f] and seen == [[f, f + 2], [f, f + 1], [f, f]] else None


FREE_REFS = _free_refs()
"""What :func:`_refs` gives an array only its chunk's tuple holds
(:func:`_free_refs`); None: chunks are never taken again."""

HISTORY_SLACK = 4096
"""Samples the :class:`Tracker`'s ring holds beyond ``history``: the
oldest leave it that many at a time (one call folds them), not on every
call."""

EARLY_LEVEL = 10.0
"""Noise deviations some channel must exceed for the :class:`Tracker` to try
the batch start (``start_level`` is the pointwise seed's); also before its
pre-trigger samples are complete (a record that starts with the signal up).
The batch start's own covariance then decides."""

HISTORY = 1 << 17
"""Samples a running :class:`Tracker` holds at least (its ``history``;
up to :data:`HISTORY_SLACK` more): the latest ones, in a ring, for a
re-seed after a divergence (whose search reads them: the batch start's
window, the integrated flux of the pointwise fits); older ones leave the
ring, their running extremes folded into the whitening's state.  131072
samples: 1.3 s at 100 kHz, longer than any record here (0.08 s at most), so
that a record's re-seeds see all of it.  34 MB at 30 coils."""

STALL = 64
"""Samples over which an integrated signal growing by less than 1 % counts
as stalled (:class:`Tracker`'s seed may then take its best fit so far)."""


@njit(cache=True)
def _fold_rows(v: np.ndarray, offset: np.ndarray, noise: np.ndarray, whole: np.ndarray, hi: np.ndarray,
               lo: np.ndarray, last: np.ndarray, clipped: np.ndarray) -> None:
    """The samples ``v`` (M, C) through the causal whitening's state (running
    extremes ``hi``, ``lo``, last two samples ``last``, clipped counts; in
    place, :func:`~magfilter.estimators.causal_kernel.whiten_one` sample by
    sample), their whitened values dropped: what :class:`Tracker` keeps of
    the samples that leave its ring."""
    z = np.empty(v.shape[1])
    mask = np.empty(v.shape[1], np.bool_)
    for i in range(v.shape[0]):
        whiten_one(v[i], offset, noise, whole, hi, lo, last, clipped, z, mask)


def passed_peak(snr: np.ndarray, determined: np.ndarray) -> bool:
    """Whether the signal so far has passed its peak or stopped growing (a
    projectile at rest), so that the best pointwise fit so far may start the
    filter when none reaches ``init_position_std``: later samples will not be
    better determined.

    Parameters
    ----------
    snr : (N,) array
        Largest channel's integrated signal-to-noise ratio at each sample
        since the trigger (:func:`magfilter.estimators.fluxfit.determined_samples`).
    determined : (N,) bool array
        Its mask of samples where the field says something.

    Returns
    -------
    bool
        True once the ratio has fallen below half its largest value, or grown
        by less than 1 % over the last :data:`STALL` samples, and only if some
        sample was determined: before that the integrated flux is the noise's
        random walk, whose rises and falls say nothing of the projectile's
        passage (a walk that peaked at 9.4 and fell to 3.3 once started a
        pointwise seed 92 samples before the data determined the state).
    """
    if snr.size == 0 or not np.any(determined):
        return False
    top = np.max(snr)
    return bool(snr[-1] < 0.5 * top or (snr.size > STALL and np.max(snr[-STALL:]) <= 1.01 * np.max(snr[:-STALL])))


class Tracker:
    """Streaming filter (the configured update): feed samples as they arrive,
    get causal estimates.  ``magfilter track --method ukf`` is this procedure
    run over the record (:func:`causal_run`), so the two agree to rounding.

    The first ``pretrigger`` samples fix the level the start waits for.
    Samples are buffered until the start can start the filter: with
    ``[seed] start = "batch"`` (default) the batch start at the last sample
    but one (:meth:`~.trajectory.BatchStart.attempt` on the samples seen so far, with
    their channel analysis and, if ``[health] polarity_check``, the polarity
    check on them), tried also before the pre-trigger is complete on a
    record whose signal is up already (some channel above
    :data:`EARLY_LEVEL` noise deviations); the pointwise seed below only
    once the signal has passed its peak or stalled (on a record without a
    pre-trigger, first the batch start accepted up to ``[seed]
    max_position_std``: :meth:`_passed_batch`).  With ``"pointwise"``:
    the pointwise seed (:func:`magfilter.estimators.seed.initial_state`);
    attempts are made every
    ``retry`` samples once some channel exceeds ``start_level`` noise
    deviations (and from then on, whatever the level), provided that,
    while the signal still rises, one cold fit at the latest usable sample is
    good enough to seed from (:meth:`_probe`): cheap tests before the
    seed's fits.  The seed takes the best fit found when none reaches
    ``init_position_std`` only once the signal has passed its peak (below
    half its largest integrated signal-to-noise ratio so far) or stopped
    growing (by less than 1 % over :data:`STALL` samples), and only once some
    sample was determined (:func:`passed_peak`): before that,
    a later sample may be better determined, and the best so far may be a
    confident wrong fit.  The buffer is then filtered at once and every later
    sample costs one compiled update.  The masks are :class:`Observations`'.

    The running filter's update has the conditional gate as well as the
    per-channel one (:func:`~.kalman.gate_outliers`): spikes, which the causal masks
    cannot find, are left out where the sample's other channels contradict
    them.  A record without a pre-trigger gets its offsets from the batch
    start's fit when zero offsets do not fit (:class:`~.trajectory.BatchStart` with
    ``offsets``; ``auto_offsets_source`` says so); the filter takes them as
    exact, and the covariances it publishes carry their error
    (:meth:`_consider`); or, with ``[ukf] offset_states`` on (``auto``: in
    :func:`causal_run` where the offsets are the batch start's), it carries
    each coil's offset as a state it updates (:func:`offsets_block`: the
    augmented Kalman update, the offsets linear in the voltages), from the
    start's joint covariance (:func:`offset_states_prior`), with no offset
    noise and no consider term (the augmented covariance carries their
    error).  A quiet pre-trigger whose far field, predicted
    from the start, exceeds one sample's noise on some coil
    (:func:`~magfilter.preprocess.far_field_held`, the rule of
    :func:`~magfilter.estimators.offsets.first_pass_offsets`) keeps its
    corrected offsets with a std of at least the far field taken out, in
    the noise and in the published covariances the same way; its batch
    start is fitted again about those offsets until the far field predicted
    from it settles (:meth:`~.trajectory.BatchStart._far_field_refit`).
    With the opt-in ``[seed] far_refit = "mean"``, under one sample's noise
    but over the window mean's own error the start is fitted again as
    well, and the refit taken where it moves the start by more than its
    std (tumbling late 1 %: the start 10-14 mm off at a 2 mm std before;
    session 18).

    Divergence recovery (``[ukf] recoveries`` times at most): when the NIS of
    the trailing ``divergence_window`` processed samples leaves its
    chi-square bound at :data:`~.trajectory.RECOVER_PROB`, the running filter goes on
    while a new start is sought (every ``retry`` samples, the batch start
    over the samples from that one on) from that sample on;
    when one is found the filter restarts from it and the estimates since
    its first sample are published again.

    Parameters
    ----------
    coils : CoilArray
    config : dict, optional
        As :func:`magfilter.config.load_config` returns (or a dict of overrides).
    noise_std : (C,) array, optional
        Known channel noise, V.
    pretrigger : int
        Samples of the quiet record start used for offsets and noise of the
        start level.
    retry : int
        Samples between attempts to start the filter.
    start_level : float
        Attempts begin once some channel exceeds this many noise deviations.
    history : int
        Samples held once the filter runs (:data:`HISTORY`): the latest
        ones (at least ``history``, up to :data:`HISTORY_SLACK` more), in a
        ring, so that memory stays flat however long
        the stream (the running filter needs only the last sample; a re-seed
        searches the samples it holds, the integrated flux of its pointwise
        fits starts at the oldest).  Until the first start every sample is
        held (the start's channel analysis and integrated flux read them
        all from the record's first).  The samples that leave the ring pass
        through the causal whitening's state first (running extremes, last
        samples, clipped counts: :func:`_fold_rows`), so that a re-seed's
        masks are those of the whole record; the pre-trigger's samples are
        kept apart for its far-field correction.  On a record of at most
        ``history`` samples nothing leaves: the result is that of a Tracker
        holding every sample, to the bit.

    Attributes
    ----------
    init : (k0, x0, p0)
        The seed the filter started from (once running; the latest re-seed).
    recoveries : list of int
        First samples of the re-seeded runs.
    attempts : int
        Seed attempts made (batch-start attempts and pointwise seeds; calls the
        batch start's cap skipped, or made with too short a window, are not counted).
    probes : int
        One-fit tests made before an attempt (:meth:`_probe`).
    offline : bool
        Set by :func:`causal_run` (the whole-record run): ``[ukf]
        offset_states = "auto"`` then carries the offsets as states where
        the batch start estimated them (:func:`offset_states_decision`);
        False (a running stream): never.
    lookahead : Shot or None
        Set by :func:`causal_run` to the record: a start whose offsets
        become states is checked against the record after it
        (:func:`start_offsets_checked`,
        the track's ``auto_start_offsets_check``); None (a running stream):
        the causal check instead (:class:`~.offset_states.CausalStartCheck`, at looks 64 x
        2^j samples after the start; also with ``[ukf] start_offsets_check
        = "causal"``; none with ``"off"``).
    start_checks : list of (int, dict)
        Each checked start's sample and the check's figures (a causal
        check's: the latest look's, :meth:`~.offset_states.CausalStartCheck.figures`).
    start_sensitivity : (12, C) array or None
        The latest start's sensitivity to the offsets it was fitted about as
        exact (SI state per volt), which the consider term starts from
        (:func:`~.trajectory.consider_start`; as :class:`FilterRun`'s); None
        where no consider term is in force, the start estimated its offsets,
        or ``[ukf] consider_start = "zero"``.
    """

    def __init__(self, coils, config: Config | dict | None = None, noise_std: np.ndarray | None = None,
                 pretrigger: int = 200, retry: int = 16, start_level: float = 50.0, history: int = HISTORY):
        if int(history) < 4 * int(retry) or int(history) < 64:
            raise ValueError(f"Tracker: history {history} is too short (at least 64 samples and 4 retry)")
        self.coils = coils
        self.history = int(history)
        self.cfg = as_config(config)
        self.noise_std = noise_std
        self.pretrigger = int(pretrigger)
        self.retry = int(retry)
        self.start_level = float(start_level)
        self.init = None
        self.recoveries: list[int] = []
        self.attempts = 0
        self.probes = 0
        self.repairs = 0
        self.flipped = np.zeros(len(coils), bool)
        self._quiet = None
        self._n = 0                              # samples so far: times _t[:_n], voltages _v[:_n]
        self._t = np.empty(1024)
        self._v = np.empty((1024, len(coils)))
        # once running, a ring of history + HISTORY_SLACK samples: sample k at k % _cap, those from _b to _n held
        self._cap: int | None = None
        self._b = 0
        self._t_last = float("nan")              # the last sample's time
        self._snap: tuple | None = None          # the whitening's state after sample _b - 1
        self._head: tuple | None = None          # the pre-trigger's times and voltages (a re-seed's far field)
        self._state: tuple[np.ndarray, np.ndarray] | None = None
        self._ch = None
        self.meas: Observations | None = None
        self._last_try = -10 ** 9
        self._seek: int | None = None            # diverged: a re-seed is sought from this sample
        self._learnt: tuple | None = None        # the offsets as states' estimates there (_reseed_channels)
        self._search: tuple[int, BatchStart, int] | None = None  # the batch start's search (its window start, oldest)
        self._cold: tuple[tuple, dict] | None = None  # a re-seed's pointwise cold fits, by sample (initial_state)
        self.start_info: dict = {}               # what the latest start decided (track attrs)
        self._cons: list | None = None           # the start's offsets' consider term (_consider)
        self.start_sensitivity: np.ndarray | None = None
        # the step's consider arguments where no term is in force (zero-size, unused): made once, not
        # on every sample
        self._no_cons = (np.zeros((12, 0)), np.zeros(0), False)
        self._opts = filter_options(self.cfg)
        o = self._opts
        self._w = merwe_weights(12, o["alpha"], o["beta"], o["kappa"])
        self._qa, self._qd = float(self.cfg.model.q_accel), float(self.cfg.model.q_dipole)
        self._window = int(self.cfg.ukf.divergence_window)
        self._max_rec = int(self.cfg.ukf.recoveries)
        self._scale: np.ndarray | None = None
        self._bound: np.ndarray | None = None    # chi-square bound of the divergence watch by degrees of freedom
        self._kernel = None                      # the compiled step, its state buffers and output blocks
        self._F = self._I = None
        self._st = None
        self._blk: tuple = ()
        self._row = 0
        self._chunk: tuple = ()                  # step_block's output rows (_rows)
        self._chunk_at = ROWS
        self._spare: tuple = ()                  # the chunk before it (_rows: reused once nothing holds it)
        self.offline = False                     # causal_run's whole-record run ([ukf] offset_states = auto)
        self._aug: tuple | None = None           # the offsets as states: augmented mean and covariance
        self.lookahead: Shot | None = None       # causal_run's record: the start's offsets checked on it
        self.start_checks: list[tuple[int, dict]] = []   # (start sample, the check's figures) of each start checked
        self._causal: CausalStartCheck | None = None    # the causal check of the running start's offsets

    @property
    def running(self) -> bool:
        """True once the filter has started."""
        return self._state is not None

    @property
    def samples(self) -> int:
        """Samples fed so far."""
        return self._n

    @property
    def oldest(self) -> int:
        """The oldest sample held (0 until the ring has been filled once; see ``history``)."""
        return self._b

    def _keep(self, times: np.ndarray | float, voltages: np.ndarray) -> None:
        """Append samples (a float time and a (C,) row, or (n,) times and
        (n, C) rows) to the history: arrays grown by doubling until the
        first start (no object per sample), then the ring (:meth:`_ring_keep`)."""
        n = self._n
        one = isinstance(times, float)
        if self._cap is not None:
            self._ring_keep(np.full(1, times) if one else times, voltages.reshape(1, -1) if one else voltages)
            return
        end = n + 1 if one else n + len(times)
        if end > self._t.shape[0]:
            size = max(2 * self._t.shape[0], end)
            t, v = np.empty(size), np.empty((size, self._v.shape[1]))
            t[:n], v[:n] = self._t[:n], self._v[:n]
            self._t, self._v = t, v
        if one:
            self._t[n] = times
            self._v[n] = voltages
        else:
            self._t[n:end] = times
            self._v[n:end] = voltages
        self._n = end
        if end:
            self._t_last = float(self._t[end - 1])

    def _ring(self, a: int, b: int) -> list[slice]:
        """The ring's slices holding samples ``a .. b - 1`` (held ones), in order."""
        if b <= a:
            return []
        cap = self._cap
        i = a % cap
        if b - a <= cap - i:
            return [slice(i, i + b - a)]
        return [slice(i, cap), slice(0, b - a - (cap - i))]

    def _fold(self, v: np.ndarray) -> None:
        """Samples leaving the ring: through the whitening's state (:func:`_fold_rows`)."""
        if v.shape[0]:
            m = self.meas
            _fold_rows(np.ascontiguousarray(v), m.offset, m.noise, m.whole, *self._snap)

    def _ring_keep(self, ts: np.ndarray, vs: np.ndarray) -> None:
        """Append samples to the ring; those they push out (the oldest held)
        are folded into the whitening's state first."""
        n, m, cap = self._n, ts.shape[0], self._cap
        end = n + m
        i = n % cap
        if end - self._b <= cap and i + m <= cap:    # room, no wrap: the common case
            self._t[i:i + m] = ts
            self._v[i:i + m] = vs
            self._n = end
            self._t_last = float(ts[-1])
            return
        b = self._b if end - self._b <= cap else max(self._b, end - self.history)
        if b > self._b:
            for sl in self._ring(self._b, min(b, n)):
                self._fold(self._v[sl])
            if b > n:
                self._fold(vs[:b - n])
            self._b = b
        j = max(b - n, 0)
        at = j
        for sl in self._ring(n + j, end):
            w = sl.stop - sl.start
            self._t[sl] = ts[at:at + w]
            self._v[sl] = vs[at:at + w]
            at += w
        self._n = end
        self._t_last = float(ts[-1])

    def _to_ring(self) -> None:
        """At the first start: the samples so far into the ring (the latest
        ``history`` of them; the older ones folded into the whitening's state), and the
        pre-trigger's samples kept apart."""
        n, cap, c = self._n, self.history + HISTORY_SLACK, len(self.coils)
        npre = min(int(self._ch.n_pretrigger), n)
        self._head = (self._t[:npre].copy(), self._v[:npre].copy())
        self._snap = (np.full(c, -np.inf), np.full(c, np.inf), np.full((2, c), np.nan), np.zeros(c, np.int64))
        t, v = self._t, self._v
        self._t, self._v, self._cap = np.empty(cap), np.empty((cap, c)), cap
        b = max(n - self.history, 0)
        self._fold(v[:b])
        self._b = self._n = b
        self._ring_keep(t[b:n], v[b:n])

    def _shot(self) -> Shot:
        """The samples held, as a shot (from sample :attr:`oldest`: index ``k`` is sample ``oldest + k``)."""
        n = self._n
        if self._cap is None:
            t, v = self._t[:n].copy(), self._v[:n].copy()
        else:
            parts = self._ring(self._b, n)
            t = np.concatenate([self._t[sl] for sl in parts])
            v = np.concatenate([self._v[sl] for sl in parts])
        return Shot(t, v, self.coils, noise_std=self.noise_std, source="stream")

    def _seed(self, shot: Shot, ch):
        """The start ``((k0, x0, p0), info)`` on ``shot`` (the samples so far), or None: with
        ``[seed] start = "batch"`` the batch start at the last sample but one
        (:class:`~.trajectory.BatchStart`, one search per window start, warm from its
        previous attempt), which :func:`~.trajectory.scan_start` makes on a whole record;
        else, or once the signal has passed its peak or stalled with no batch
        start accepted, the pointwise seed (on a record without a
        pre-trigger, first :meth:`_passed_batch`)."""
        from ..data import MagfilterError
        from .fluxfit import determined_samples, flux_problem

        first = max(int(ch.trigger), 0)
        note: dict = {}
        if self.cfg.seed.start == "batch":
            first_at = first + self._b               # the window's first sample, in the stream
            if self._search is None or self._search[0] != first_at:
                # (a re-seed's window starts at its divergence: never from the record's first sample)
                self._search = (first_at, BatchStart(self.cfg, offsets=True, from_record=self._seek is None),
                                self._b)
            elif self._search[2] != self._b:         # samples left the ring during the search
                self._search[1].rebase(self._b - self._search[2])
                self._search = (first_at, self._search[1], self._b)
            search = self._search[1]
            made = search.attempts
            got = search.attempt(shot, ch, shot.n_samples - 2, first)
            self.attempts += search.attempts - made
            if got is not None:
                return got
            if search.cap_note():
                note["auto_start_cap"] = search.cap_note()
                if self._seek is not None:
                    # a re-seed search capped while the filter runs on: said in the track
                    self.start_info = dict(self.start_info, **note)
        with np.errstate(all="ignore"):
            determined, snr = determined_samples(flux_problem(shot, ch), self.cfg.seed)
        if snr.size <= first:
            return None
        passed = passed_peak(snr[first:], determined[first:])
        if self.cfg.seed.start == "batch" and not passed:
            return None
        if not passed:
            self.probes += 1
            if not self._probe(shot, ch):
                return None
        self.attempts += 1
        # a re-seed keeps its channel analysis: its cold fits carry over to the next try
        if self._seek is None:
            cold = None
        else:
            if self._cold is None or self._cold[0] != (self._seek, self._b):
                self._cold = ((self._seek, self._b), {})
            cold = self._cold[1]
        try:
            k0, x0, p0, info = initial_state(shot, self.cfg, ch, fallback=passed, cold=cold)
        except MagfilterError:
            return None
        if passed and self.cfg.seed.start == "batch" and not ch.n_pretrigger:
            got = self._passed_batch(shot, ch, first)
            if got is not None:
                got[1].update(note)
                return got
        return (k0, x0, p0), dict(info, init_source="pointwise",
                                  auto_init=pointwise_why(k0, False, self.cfg.seed.start), **note)

    def _passed_batch(self, shot: Shot, ch, first: int) -> tuple[tuple[int, np.ndarray, np.ndarray], dict] | None:
        """Where the pointwise fallback would start the filter (the signal
        passed its peak with no batch start accepted) on a record without a
        pre-trigger: the batch start at the last sample but one accepted up
        to ``[seed] max_position_std`` (the fallback's own limit) instead
        of ``start_position_std``, warm from the search's last consistent
        solve; ``((k0, x0, p0), info)`` or None (then the pointwise seed, as
        before).  Only in its place: where no pointwise seed is determined
        the Tracker waits as before (a wide batch start with the offsets
        unknown, accepted there, made complex_manoeuvre late 0.1 % with
        every fault, seed 2, 2.76 mm at coverage 0.72 against 1.49 at 1.00).

        The pointwise seed integrates the field from the record's first
        sample, which it takes as zero less a far field extrapolated from
        its own fits; without a pre-trigger that sample is near the array,
        and the seed's covariance leaves the constant's error out (process
        model 0.7 m start, 0.1 %, seed 16: the seed 74 mm off along x at 8
        of its deviations, position NEES 68; fed the true constant, 2 mm at
        NEES 1).  The batch solve fits the voltages, which hold no such
        constant, and its covariance is the solve's (the same shot: 2 mm at
        a position std of 3.4 mm, rejected by the 3 mm limit only).
        """
        import dataclasses

        sc = self.cfg.seed
        cfg = dataclasses.replace(self.cfg, seed=dataclasses.replace(sc, start_position_std=float(sc.max_position_std)))
        wide = BatchStart(cfg, offsets=True)
        if self._search is not None:
            wide.trajectory = self._search[1].trajectory
        got = wide.attempt(shot, ch, shot.n_samples - 2, first)
        self.attempts += wide.attempts
        if got is None:
            return None
        said = got[1]["auto_init"].replace("< [seed] start_position_std", "< [seed] max_position_std")
        # (its offsets' covariance as the fit's: where it is too narrow for the offsets as states, the check
        # of the start's offsets widens it, start_offsets_checked)
        got[1]["auto_init"] = (said + "; the signal had passed its peak with no start below [seed] start_position_std"
                               ", and without a pre-trigger the pointwise seed's constant of integration is not known")
        return got

    def _probe(self, shot: Shot, ch) -> bool:
        """The cheap test before a full seed: one cold fit at the latest
        sample a seed could start from (``init_window`` + 1 before the end).
        While the signal rises, an earlier sample is not better determined:
        if this one is not (position std below ``init_position_std``, inside
        the grown box) the seed's scan would find none."""
        from .seed import determined_at

        k = shot.n_samples - int(self.cfg.seed.init_window) - 2
        return k >= max(ch.trigger, 0) and determined_at(shot, ch, k, self.cfg.seed)

    def _try_start(self) -> Estimates | None:
        """A start (or, while a re-seed is sought, a re-seed) on the samples
        held: the backlog's estimates from its first sample, or None."""
        import dataclasses

        shot = self._shot()
        if self._seek is None:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                ch = analyse_channels(shot)
            early = shot.n_samples < self.pretrigger
            if ch.trigger >= shot.n_samples - 1 or (ch.n_pretrigger == 0 and self.cfg.seed.start != "batch"):
                return None
            if early:
                # before the pre-trigger is complete, only on a record whose signal is up already
                with np.errstate(invalid="ignore"):
                    level = np.nanmax(np.abs(shot.voltage - ch.offset) / ch.noise)
                if not level > EARLY_LEVEL:
                    return None
            got = self._seed(shot, ch)
            if got is None:
                return None
            init, info = got
            if self.cfg.health.polarity_check:
                from ..health import polarity_check

                # judged on the seed's window only (the fits there are determined; earlier,
                # weaker samples of a prefix give slopes of either sign)
                among = np.zeros(shot.n_samples, bool)
                among[max(init[0] - int(self.cfg.seed.init_window), 0):] = True
                flipped = polarity_check(shot, ch, among=among, seed=self.cfg.seed)[0]
                if flipped.any():
                    ch.flipped = flipped
                    got = self._seed(shot, ch)
                    if got is None:
                        return None
                    init, info = got
                self.flipped = ch.flipped
        else:
            b = self._b                          # the shot held starts at sample b
            base = self._reseed_channels()
            ch = dataclasses.replace(base, trigger=max(self._seek, b) - b)
            if b and ch.saturated is not None:
                ch = dataclasses.replace(ch, saturated=ch.saturated[b:], spikes=ch.spikes[b:])
            got = self._seed(shot, ch)
            if got is None or got[0][0] > shot.n_samples - 1:
                return None
            init, info = got
            ch = base
            self.recoveries.append(int(init[0]) + b)
            self._seek = None
            said, k_said = str(self.start_info.get("auto_offset_states", "")), int(self.init[0])
            self.start_info = info
            out = self._start(shot, ch, init, b)
            # (an earlier start's refusal of offset_states = on kept beside the re-seed's decision)
            self.start_info["auto_offset_states"] = reseed_states_said(said, self.start_info["auto_offset_states"],
                                                                       k_said, self.init[0])
            return out
        self.start_info = info
        return self._start(shot, ch, init)

    def _reseed_channels(self):
        """The channels a re-seed fits and restarts with: the running
        filter's, and after a run with the offsets as states, with the
        offsets it had learnt at the divergence in force (:meth:`offset_states`
        then; their std its covariance's), not its start's, which a re-seed
        would otherwise take as exact (review 13 finding 2: straight_yaw late
        with offsets, 0.1 %, a re-seed at sample 407 restarted on offsets
        0.32 noise deviations rms off where the states had them to 0.055).
        Only samples before the re-seed's window (which begins at the
        divergence) informed them: no sample counts twice.  Their kind stays
        ``batch start`` (estimates from the data: the re-seed's batch start
        does not fit them again, and ``auto`` takes them as exact, their std
        in the noise; ``on`` carries them as states again, uncorrelated)."""
        if self._learnt is None:
            return self._ch
        off, std = self._learnt
        return self._ch.with_offsets(off, std, "batch start", f"the offsets as states' estimates at the divergence "
                                     f"(sample {self._seek}), from {self._ch.offset_source}")

    def _start(self, shot: Shot, ch, init, base: int = 0) -> Estimates:
        """Start (or restart) the filter from ``init`` on ``shot`` (the
        samples held, from sample ``base`` on: ``init[0]`` is the shot's
        index); returns the backlog's estimates, from the start's first
        sample to the last one held, as arrays."""
        self.init = (int(init[0]) + base, init[1], init[2])
        start_pass = self.start_info.pop("init_offsets_sensitivity", None)     # (not a track attr)
        self.start_sensitivity = None
        from ..preprocess import FAR_FIELD_HELD, far_field_held, far_field_offsets

        # the filter takes the offsets as exact: less the far field in the pre-trigger (or the batch
        # start's estimates where none measured them), their std in the noise
        exact = ch.offset_kind == "pretrigger" and ch.offsets_exact
        if "init_offsets_V" in self.start_info:
            pass                                 # the fit's offsets (the pre-trigger's, or zero, plus its estimates)
        elif base == 0:
            ch = far_field_offsets(shot, ch, init[0], init[1], init[2])   # the start's covariance: the std
        else:
            # the pre-trigger has left the ring: its samples kept apart, and the start's time
            ht, hv = self._head
            k0 = int(init[0]) + base
            if k0 >= ht.size:
                ht, hv = np.r_[ht, shot.time[init[0]]], np.vstack([hv, shot.voltage[init[0]]])
            hs = Shot(ht, hv, self.coils, noise_std=self.noise_std, source="stream")
            ch = far_field_offsets(hs, ch, min(k0, self._head[0].size), init[1], init[2])
        if "init_offsets_V" in self.start_info and not ch.offsets_from_data:
            ch = start_offsets(ch, self.start_info)
            self._cons = []
        elif ch.far_field_V is not None and ch.offset_std is not None and self.cfg.health.offsets == "auto" \
                and exact and far_field_held(ch) > FAR_FIELD_HELD:
            # a quiet pre-trigger that held the far field above one sample's noise on some coil (the rule
            # of offsets.first_pass_offsets, which the causal start cannot follow: no first pass over the
            # record): the corrected offsets' error is bounded by the whole correction, not by the
            # prediction's std (tumbling late 0.1 %: 1.0-1.3 noise deviations rms, up to 2.9, against a
            # std of 0.22), and the published covariances carry it (_consider)
            ch = ch.with_offsets(ch.offset, np.maximum(ch.offset_std, np.abs(ch.far_field_V)), ch.offset_kind,
                                 f"{ch.offset_source}; std at least the far field taken out (the window held "
                                 f"up to {far_field_held(ch):.3g} noise deviations)", far_field_V=ch.far_field_V)
            self._cons = []
        aug, aug_why = offset_states_decision(self.cfg.ukf.offset_states, ch, self.start_info, self.offline)
        self.start_info["auto_offset_states"] = aug_why + (offset_states_update_said(self._opts["update"]) if aug
                                                           else "")
        # (the channels the filter runs with; with the offsets as states their error is a state, not noise)
        fch = self._ch = ch if aug else ch.with_offset_noise()
        if fch.offset_noise and self.cfg.ukf.consider_offsets == "all":    # ("auto": start, as stream runs)
            # any offsets' estimate with a std (also the pre-trigger's mean, n samples: noise / sqrt n, the
            # same error on every sample, which the std in each sample's noise does not represent): its
            # error in the published covariances (ukf 1 % far seed 1, 20 draws: coverage 0.88 -> 0.93, NEES
            # 14.5 -> 12.8; ukf_updates.md session 12)
            self._cons = []
        if self._cons is not None:
            # from this start on: its offsets' error, whitened by the filter's noise, and no effect yet
            s0 = np.zeros((12, len(self.coils)))
            if "init_offsets_response" in self.start_info:
                # the start's own error through the offsets (its covariance has that part too: left in)
                s0 = self.start_info["init_offsets_response"] * (fch.noise / ch.noise)[None]
            elif start_pass is not None and not aug:
                # a start fitted about offsets taken as exact: its error through them ([ukf] consider_start),
                # worked out only here, where the published covariances carry the term
                self.start_sensitivity, self.start_info["auto_consider_start"] = consider_start(start_pass, self.cfg)
                if self.start_sensitivity is not None:
                    s0 = self.start_sensitivity * fch.noise[None]
            self._cons = [np.nan, np.array(s0, dtype=float),
                          np.ascontiguousarray((fch.offset_std / fch.noise) ** 2, dtype=float),
                          measurement_params(self.coils.position, self.coils.axis, self.coils.sensitivity / fch.noise),
                          np.zeros((0, 12, len(self.coils))), float(self._opts["model_error"])]
        if aug:
            self._cons = None                    # the offsets are states: their error is in the covariance
        self.start_info["auto_offset_noise"] = offset_noise_said(ch, fch)
        self.start_info["auto_offsets_far_field"] = far_field_said(ch)
        self.meas = m = Observations(self.coils, fch)
        if base:
            # the whitening's state after the samples that left the ring
            m._hi, m._lo, m._last, m.clipped = (a.copy() for a in self._snap)
        zm = m.whiten(shot.voltage)
        o = dict(self._opts, backend="fast")
        if aug:
            y0, pa0 = offset_states_prior(fch, self.start_info, init, float(self.cfg.ukf.offset_prior))
            mode = self.cfg.ukf.start_offsets_check
            if self.lookahead is not None and mode == "auto":
                pa0 = self._check_start_offsets(fch, init, base, y0, pa0)
            run, self._aug = offsets_filter(shot, self._qa, self._qd, init, fch, zm, y0, pa0,
                                            float(o["model_error"]), float(o["gate"]), int(o["iterations"]))
            self._causal = self._causal_check(int(init[0]) + base, y0, pa0, mode)
        else:
            self._aug = self._causal = None
            self.start_info["auto_start_offsets_check"] = ("not made: the offsets are not states of the filter "
                                                           "(auto_offset_states)")
            run = run_filter(shot, self._qa, self._qd, init, fch, **o, zmask=zm, outlier_gate=True)
        self.repairs += run.repairs
        self._state = (run.x[-1], run.p[-1])
        sc = self._scale = state_scale(init[1])
        c = len(self.coils)
        # the compiled step's state (:data:`~magfilter.estimators.causal_kernel.StepState`): the
        # Observations, the last posterior (scaled), the divergence watch; the Observations then
        # keep their running state in it
        o = self._opts
        self._F, self._I = new_state(c, self._window, UPDATES[o["update"]], int(o["iterations"]))
        st = views(self._F, self._I)
        wm, wc, spread = self._w
        for name, value in (("offset", m.offset), ("noise", m.noise), ("hi", m._hi), ("lo", m._lo),
                            ("last", m._last), ("params", m.params), ("x", run.x[-1] / sc),
                            ("p", run.p[-1] / np.outer(sc, sc)), ("scale", sc), ("wm", wm), ("wc", wc),
                            ("consts", (self._qa, self._qd, o["model_error"], o["gate"], spread)),
                            ("whole", m.whole), ("clipped", m.clipped)):
            getattr(st, name)[...] = value
        if self._bound is None or self._bound.size != st.bound.size:
            self._bound = chi2.ppf(RECOVER_PROB, np.maximum(np.arange(st.bound.size), 1))
        st.bound[:] = self._bound
        m._hi, m._lo, m._last, m.clipped = st.hi, st.lo, st.last, st.clipped
        self._st = st
        self._kernel = causal_step if self._aug is None else self._offsets_step
        self._row = BLOCK
        ks = np.arange(run.k0, shot.n_samples)
        pk = run.p[run.k0:]
        # the channels each update used: the whitening's usable mask (clipped runs, rails, missing and
        # whole channels out) less the gated ones, on samples with an update
        used = zm[1][ks] & ~run.rejected[ks] & np.isfinite(run.nis[ks])[:, None]
        self._consider(shot.time[ks], run.x_prior[ks], pk, used)
        nis = np.ascontiguousarray(run.nis[ks], dtype=float)
        dof = np.ascontiguousarray(run.n_used[ks], dtype=float)
        out = Estimates(shot.time[ks], run.x[ks], pk, np.ones(ks.size, bool), nis, run.n_used[ks].astype(np.int64),
                        ks + base, run.rejected[ks])
        first = watch_run(nis, dof, st.ring_nis, st.ring_dof, st.ring_ok, st.count, self._armed(), st.bound)
        if self._cap is None:
            self._to_ring()
        if first >= 0:
            self._diverged(int(ks[first]) + base)
        if self._causal is not None and self._causal.due == self._n:
            self._causal_look()
        return out

    def _causal_check(self, k0: int, y0: np.ndarray, pa0: np.ndarray, mode: str) -> CausalStartCheck | None:
        """The causal check of the start's offsets (:class:`~.offset_states.CausalStartCheck`) where the Tracker has no record
        after the start (a running stream; ``[ukf] start_offsets_check = "causal"``: always), or None; the
        track's ``auto_start_offsets_check`` says which."""
        if mode == "off":
            self.start_info["auto_start_offsets_check"] = "not made ([ukf] start_offsets_check = off)"
            return None
        if self.lookahead is not None and mode == "auto":
            return None                          # (the record after the start was read: start_offsets_checked)
        if "init_offsets_cov" not in self.start_info:
            self.start_info["auto_start_offsets_check"] = ("not made: the offsets in force are not a batch start's "
                                                           "estimates")
            return None
        known = np.diag(np.asarray(self.start_info["init_offsets_cov"], float)) > 0.0
        chk = CausalStartCheck(k0, y0, pa0, known, self._n)
        self.start_checks.append((k0, {}))
        self.start_info["auto_start_offsets_check"] = chk.said()
        return chk

    def _causal_look(self) -> None:
        """The causal check's look due now (the running offsets as states); where it fails, the running
        posterior becomes the widened prior's (:meth:`~.offset_states.CausalStartCheck.look`), and the track says so."""
        chk = self._causal
        got = chk.look(self._aug[0], self._aug[1])
        if got is not None:
            y, pa = self._aug[0], self._aug[1]
            y[...], pa[...] = got
            sc = self._scale
            self._st.x[...] = y[:12]
            self._st.p[...] = pa[:12, :12]
            self._state = (y[:12] * sc, pa[:12, :12] * np.outer(sc, sc))
            r = chk.looks[-1]
            warnings.warn(f"Tracker: the start's offsets failed the causal check at sample {r['sample']} (p = "
                          f"{r['p']:.2g} < {r['level']:.2g}): the offsets' prior widened {r['widened']:.3g}x in std "
                          "from here on (auto_start_offsets_check)", stacklevel=3)
        figures = chk.figures()
        self.start_checks[-1] = (chk.k0, figures)
        self.start_info.update(figures, auto_start_offsets_check=chk.said())

    def _check_start_offsets(self, fch, init, base: int, y0: np.ndarray, pa0: np.ndarray) -> np.ndarray:
        """The start's offsets against the samples after it (:func:`start_offsets_checked`); returns
        the augmented prior covariance to start from (``pa0``, or widened where the check fails)."""
        k0 = int(init[0]) + base
        pa, figures, said = start_offsets_checked(self.lookahead, fch, k0, init, y0, pa0, self.start_info,
                                                  self._qa, self._qd, float(self._opts["model_error"]),
                                                  float(self._opts["gate"]), int(self._opts["iterations"]))
        self.start_checks.append((k0, figures))
        self.start_info.update(figures, auto_start_offsets_check=said)
        return pa

    def _consider(self, times: np.ndarray, x: np.ndarray, p: np.ndarray, used: np.ndarray) -> None:
        """Add to the published covariances ``p`` (M, 12, 12), in place, the
        error of the offsets in force (the pre-trigger's mean, less its far
        field, or the batch start's estimates, :func:`~.trajectory.start_offsets`; with
        ``[ukf] consider_offsets = "all"``, else only the last two): a
        Schmidt (consider) term ``S Sigma S^T``.

        The filter takes those offsets as exact, so their error ``e``
        (whitened, ``Sigma`` diagonal from their std) is the same on every
        sample and enters each update through the gain: the state's error
        carries ``S e`` with ``S_k = (I - K_k H_k) F_k S_(k-1) - K_k E_k``
        (``E_k`` the channels the update used: the whitening's usable mask
        less the gated channels; ``K_k = P_k H_k^T R_k^-1`` from the
        posterior and the update's Jacobian, at its prior mean), from zero at
        the start.  The filter's own covariance (its next prior, the gate
        and the NIS) is unchanged; only what it publishes is widened.  This
        is the start's backlog (:func:`~.kalman.consider_run`, compiled); the
        running step carries the term itself, on the same sensitivity
        (:func:`causal_block`).

        Parameters
        ----------
        times : (M,) array
        x : (M, 12) array
            The updates' linearisation points (their prior means, SI) of samples ``ks`` (M,), in order.
        p : (M, 12, 12) array
            Their posterior covariances (SI), widened in place.
        used : (M, C) bool array
            The channels each update used (none on a sample without one).
        """
        if self._cons is None or len(times) == 0:
            return
        t_prev, sens, sig2, params, no_path, me = self._cons
        pc = np.ascontiguousarray(p)
        out = consider_run(times, t_prev, sens, np.ascontiguousarray(x, dtype=float), params,
                           np.ascontiguousarray(used), pc, sig2, me, no_path)
        if pc is not p:
            p[...] = pc
        sens[...] = out                          # (the running step's sensitivity: the same array)
        self._cons[0] = times[-1]

    def _consider_args(self) -> tuple[np.ndarray, np.ndarray, bool]:
        """The running step's consider arguments (:func:`causal_block`): the
        sensitivity (updated in place), the offsets' whitened variances and
        whether the term is in force."""
        if self._cons is None:
            return self._no_cons
        return self._cons[1], self._cons[2], True

    def _offsets_step(self, dt: float, v: np.ndarray, armed: bool, fbuf: np.ndarray, ibuf: np.ndarray,
                      xb: np.ndarray, pb: np.ndarray, rb: np.ndarray, row: int,
                      *consider: object) -> tuple[float, int, int, bool]:
        """:func:`causal_step` with the offsets as states (:func:`offsets_block` over one sample;
        ``consider``, :meth:`_consider_args`'s, is unused: no consider term on this path)."""

        nisb, usedb = np.empty(1), np.empty(1, np.int64)
        _, rep, div = offsets_block(np.full(1, dt), 0.0, v.reshape(1, -1), armed, fbuf, ibuf, *self._aug, xb, pb,
                                    rb, nisb, usedb, row)
        return float(nisb[0]), int(usedb[0]), rep, div

    def offset_states(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The offsets the filter carries as states (``[ukf] offset_states``):
        their estimates and std (C,), V, at the latest sample; None where it
        takes them as exact."""
        if self._aug is None:
            return None
        y, pa = self._aug[0], self._aug[1]
        c = len(self.coils)
        d = y[12:]
        return (self._ch.offset + d * self._ch.noise,
                np.sqrt(np.maximum(np.diag(pa)[12:], 0.0)) * self._ch.noise[:c])

    def _armed(self) -> bool:
        """Whether the divergence watch may flag a divergence now."""
        return self._seek is None and len(self.recoveries) < self._max_rec

    def _diverged(self, k: int) -> None:
        """The trailing NIS window left its chi-square bound at sample ``k``
        (:func:`~.trajectory.first_divergence`'s test, causally): seek a re-seed from the
        next sample on."""
        self._seek = max(k, self.init[0] + 1)
        self._learnt = self.offset_states()
        self._last_try = -10 ** 9

    def step(self, t: float, voltages: np.ndarray) -> list[Estimate]:
        """Add one sample; returns the estimates that became available: none
        while waiting, the whole backlog when the filter starts (or restarts
        after a divergence), then one per sample.

        Once running, a sample is one compiled call
        (:func:`causal_step`: whitening
        and masks, predict and update, the divergence watch)."""
        v = np.ascontiguousarray(voltages, dtype=float)
        if not self.running:
            got = self._wait_one(float(t), v)
            return [] if got is None else got.listed()
        t = float(t)
        k = self._n
        dt = t - self._t_last
        self._keep(t, v)
        r = self._row
        if r == BLOCK:                           # output rows for the next samples
            c = len(self.coils)
            self._blk = (np.empty((BLOCK, 12)), np.empty((BLOCK, 12, 12)), np.empty((BLOCK, c), bool))
            r = 0
        xb, pb, rb = self._blk
        nis, used, rep, div = self._kernel(dt, v, self._armed(), self._F, self._I, xb, pb, rb, r,
                                           *self._consider_args())
        self._row = r + 1
        self.repairs += rep
        x, p = xb[r], pb[r]
        self._state = (x, p)
        est = [Estimate(t, x, p, True, nis, used, k, rb[r])]
        if self._causal is not None and self._causal.due == self._n:
            self._causal_look()
        if div:
            self._diverged(k)
        if self._seek is not None and k + 1 - self._last_try >= self.retry:
            self._last_try = k + 1
            again = self._try_start()
            if again is not None:
                return again.listed()
        return est

    def _wait_one(self, t: float, v: np.ndarray) -> Estimates | None:
        """One sample while the filter waits for its start (:meth:`step`):
        kept; the pre-trigger's analysis at its last sample; a start tried
        when due.  Returns the backlog's estimates if the filter started."""
        self._keep(t, v)
        n = self._n
        if n == self.pretrigger:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                self._quiet = analyse_channels(self._shot())
        if n > self.pretrigger and n - self._last_try >= self.retry:
            q = self._quiet
            with np.errstate(invalid="ignore"):
                level = EARLY_LEVEL if self.cfg.seed.start == "batch" else self.start_level
                armed = self._last_try > 0 or np.nanmax(np.abs(v - q.offset) / q.noise) > level
            if armed:                            # once begun, attempts go on (the signal may fall again)
                self._last_try = n
                return self._try_start()
        elif n < self.pretrigger and n % self.retry == 0 and self.cfg.seed.start == "batch":
            tried = self.attempts                # a record that starts with the signal up (_try_start decides)
            out = self._try_start()
            if self.attempts > tried:
                self._last_try = n
            return out
        return None

    def _rows(self, ts: np.ndarray, k0: int) -> Estimates:
        """Output rows for the running estimates of samples ``k0 ..`` at
        times ``ts``: views of the next free rows of a chunk of
        :data:`ROWS` (a fresh chunk when too few are left; rows are never
        handed out twice, so what a call returned stays as it was), or
        arrays of their own for a block longer than a chunk.

        The chunk before the current one is taken again, instead of a fresh
        one, when nothing else holds any of its arrays (no view of its rows
        is left: every estimate handed out of it has been let go, so none can
        change): their reference counts are the one :data:`FREE_REFS`
        measured at start-up on arrays held alike (never, where that
        measurement did not tell held from free); a fresh chunk's pages cost
        about 0.4 us a sample at 30 coils (the operating system's first
        touch of 1.2 MB every :data:`ROWS` samples)."""
        m, c = ts.shape[0], len(self.coils)
        if m > ROWS:
            return Estimates(ts, np.empty((m, 12)), np.empty((m, 12, 12)), np.ones(m, bool), np.empty(m),
                             np.empty(m, np.int64), np.arange(k0, k0 + m), np.empty((m, c), bool))
        a = self._chunk_at
        if a + m > ROWS or not self._chunk:
            old, spare = self._chunk, self._spare
            # only the tuple holds each array (the count measured at start-up, FREE_REFS): no view is left
            if spare and FREE_REFS is not None and all(n == FREE_REFS for n in _refs(spare)):
                spare[2][:] = True               # (valid: as np.ones gives it)
                self._chunk = spare
            else:
                self._chunk = (np.empty((ROWS, 12)), np.empty((ROWS, 12, 12)), np.ones(ROWS, bool),
                               np.empty(ROWS), np.empty(ROWS, np.int64), np.empty((ROWS, c), bool))
            self._spare = old
            a = 0
        self._chunk_at = a + m
        x, p, ok, nis, used, rej = self._chunk
        b = a + m
        return Estimates(ts, x[a:b], p[a:b], ok[a:b], nis[a:b], used[a:b], np.arange(k0, k0 + m), rej[a:b])

    def wait_block(self, times: np.ndarray, voltages: np.ndarray) -> int:
        """While the filter waits for its start: keep the samples of a block
        up to the first one whose :meth:`step` would do more than keep it
        (the pre-trigger's analysis, or a try at the start); returns how many
        were kept (all of them if none would).  The same decisions as
        :meth:`step` sample by sample (the level test on the whole block at
        once), so that a stream waiting for the signal costs a copy per
        sample, not a call.  0 once running."""
        if self.running:
            return 0
        t = np.asarray(times, dtype=float).reshape(-1)
        v = np.asarray(voltages, dtype=float).reshape(t.shape[0], -1)
        m, done = t.shape[0], 0
        pre, retry = self.pretrigger, self.retry
        batch = self.cfg.seed.start == "batch"
        while done < m:
            n0, rest = self._n, m - done             # the next sample makes n0 + 1 samples
            if n0 + 1 < pre:
                take = min(rest, pre - 1 - n0)       # the samples before the pre-trigger's last
                stop = False
                if batch:                            # a try at each multiple of retry (_wait_one)
                    nxt = (n0 // retry + 1) * retry
                    if nxt - n0 <= take:
                        take, stop = nxt - n0 - 1, True
                self._keep(t[done:done + take], v[done:done + take])
                done += take
                if stop:
                    return done
                continue
            if n0 + 1 == pre:                        # the pre-trigger's analysis: _wait_one
                return done
            s0 = max(self._last_try + retry - (n0 + 1), 0)   # the first sample a try is due at
            stop = rest
            if s0 < rest:
                if self._last_try > 0:
                    stop = s0
                else:
                    q = self._quiet
                    level = EARLY_LEVEL if batch else self.start_level
                    with np.errstate(invalid="ignore"), warnings.catch_warnings():
                        warnings.simplefilter("ignore", RuntimeWarning)
                        over = np.flatnonzero(np.nanmax(np.abs(v[done + s0:] - q.offset) / q.noise, axis=1) > level)
                    if over.size:
                        stop = s0 + int(over[0])
            self._keep(t[done:done + stop], v[done:done + stop])
            return done + stop
        return done

    def _look_cut(self, m: int) -> int:
        """How many of the next ``m`` samples go in one compiled call: up to the
        causal check's look (the same samples as :meth:`step`'s; at least one,
        so that a look already due can never empty the block or cut it from its end)."""
        if self._causal is not None and self._causal.due - self._n < m:
            return max(self._causal.due - self._n, 1)
        return m

    def step_rows(self, times: np.ndarray, voltages: np.ndarray, state: np.ndarray, covariance: np.ndarray,
                  rejected: np.ndarray, nis: np.ndarray, channels_used: np.ndarray) -> tuple[int, Estimates | None]:
        """The running filter over the first samples of a block in one
        compiled call, into the caller's rows: :meth:`step_block`'s running
        case without its output arrays (a stream that formats the rows at
        once, :func:`magfilter.stream.run_stream`, needs none of its own).

        Parameters
        ----------
        times : (n,) float array
        voltages : (n, C) float array, C-contiguous
        state, covariance, rejected, nis, channels_used : arrays of >= n rows
            Receive sample ``i``'s estimate in row ``i``: (12,), (12, 12), (C,) bool, NIS, channels used
            (as :class:`Estimates`' fields).

        Returns
        -------
        done : int
            Samples taken (the rows written): up to the causal check's look
            or the first sample whose divergence watch fires, else all; 0 (nothing
            taken) while the filter waits for its start or seeks a re-seed
            (then :meth:`step_block`).
        again : Estimates or None
            The backlog of a re-seed made at the last sample taken (its row
            is then not a published estimate: the backlog holds that sample's);
            None otherwise.
        """
        if self._state is None or self._seek is not None:
            return 0, None
        m = self._look_cut(times.shape[0])
        ts, vi = (times, voltages) if m == times.shape[0] else (times[:m], voltages[:m])
        k0 = self._n
        if self._aug is None:
            done, rep, div = causal_block(ts, self._t_last, vi, self._armed(), self._F, self._I, state, covariance,
                                          rejected, nis, channels_used, 0, *self._consider_args())
        else:
            done, rep, div = offsets_block(ts, self._t_last, vi, self._armed(), self._F, self._I, *self._aug,
                                           state, covariance, rejected, nis, channels_used, 0)
        self._keep(ts[:done] if done < m else ts, vi[:done] if done < m else vi)
        self.repairs += rep
        self._state = (state[done - 1].copy(), covariance[done - 1].copy())
        if self._causal is not None and self._causal.due == self._n:
            self._causal_look()
        if div:
            k = k0 + done - 1
            self._diverged(k)
            if self._seek is not None and k + 1 - self._last_try >= self.retry:
                self._last_try = k + 1
                return done, self._try_start()
        return done, None

    def step_block(self, times: np.ndarray, voltages: np.ndarray) -> Estimates:
        """Add a block of samples (``times`` (n,), ``voltages`` (n, C)); returns
        the estimates that became available, as arrays: exactly what
        :meth:`step` called on each sample in turn would return, one list
        after the other (the same arithmetic, so equal to the bit).

        While the filter runs (and seeks no re-seed) the samples go through
        the compiled step in one call (:func:`causal_block`), until a
        divergence; while it waits for its start they are kept a stretch at
        a time (:meth:`wait_block`) up to each sample that tries it; a
        re-seed's search goes sample by sample through :meth:`step`."""
        times = np.asarray(times, dtype=float).reshape(-1)
        v = np.ascontiguousarray(voltages, dtype=float)
        n, c = times.shape[0], len(self.coils)
        if v.shape != (n, c):
            raise ValueError(f"step_block: voltages of shape {v.shape}, expected ({n}, {c})")
        parts: list[Estimates] = []
        i = 0
        while i < n:
            if not self.running:
                i += self.wait_block(times[i:], v[i:])
                if i < n:
                    got = self._wait_one(float(times[i]), v[i])
                    if got is not None:
                        parts.append(got)
                    i += 1
                continue
            if self._seek is not None:
                parts.append(Estimates.of(self.step(times[i], v[i]), c))
                i += 1
                continue
            ts = times[i:] if i else times
            m = self._look_cut(ts.shape[0])
            if m < ts.shape[0]:
                ts = ts[:m]
            blk = self._rows(ts, self._n)
            done, again = self.step_rows(ts, v[i:i + m], blk.state, blk.covariance, blk.rejected, blk.nis,
                                         blk.channels_used)
            if done < m:                         # the divergence watch fired inside the block
                blk = blk.take(slice(0, done))
            i += done
            if again is not None:                # the last sample's estimate is in the new backlog
                parts.append(blk.take(slice(0, done - 1)))
                parts.append(again)
                continue
            parts.append(blk)
        if not parts:
            return Estimates.of([], c)
        return parts[0] if len(parts) == 1 else Estimates.join(parts, c)

    def run(self, shot: Shot) -> Track:
        """The batch call: the whole shot at once (same as ``magfilter track --method ukf``)."""
        return track(shot, self.cfg, method="ukf")


def recovered_samples(index: np.ndarray, running: np.ndarray, nis: np.ndarray, used: np.ndarray,
                      restarts: list[int], n: int, window: int) -> np.ndarray:
    """(N,) bool: the samples whose last published causal estimate is the
    filter's (:func:`causal_run`'s ``processed``).

    Every sample with a running estimate counts, except, before each
    re-seed, those from the first sample of the trailing NIS window that
    left its bound (:func:`~.trajectory.first_divergence`'s test on that run's
    estimates, at :data:`~.trajectory.RECOVER_PROB`) up to the re-seed: the diverged
    filter's.  The estimates before that window were the filter's while its
    innovations stayed inside their bounds, and are kept (they were counted
    invalid from the first start to the latest re-seed).  A run whose
    divergence is not found again is left out whole.

    Parameters
    ----------
    index : (M,) int array
        The samples that have a last published estimate.
    running : (M,) bool array
        Whether that estimate is the running filter's.
    nis, used : (N,) arrays
        Each sample's NIS and channels used (of its last estimate).
    restarts : list of int
        The re-seeds' first samples, in order.
    n : int
        Samples in the record.
    window : int
        ``[ukf] divergence_window``.
    """
    from itertools import pairwise

    out = np.zeros(n, bool)
    out[index[running]] = True
    if not out.any():
        return out
    starts = [int(np.argmax(out))] + list(restarts)
    for a, b in pairwise(starts):
        seg = np.zeros(n, bool)
        seg[a:b] = out[a:b]
        ok = seg & (used > 0) & np.isfinite(nis)
        j = window_divergence(ok, nis, used, window, RECOVER_PROB)
        first = None if j is None else int(np.flatnonzero(ok[:j + 1])[-window])
        out[a if first is None else first:b] = False
    return out


def causal_run(shot: Shot, cfg: Config) -> tuple[FilterRun, Tracker]:
    """The causal filter over a whole record: the shot fed through
    :meth:`Tracker.step_block` (the same as :meth:`Tracker.step` sample by
    sample, to the bit), each sample's last estimate kept
    (a re-seed replaces the estimates from its first sample on; the
    diverged filter's before it are not processed, the earlier ones are:
    :func:`recovered_samples`).  Returns the run (priors not kept: NaN) and the tracker."""
    n, c = shot.n_samples, len(shot.coils)
    x = np.full((n, 12), np.nan)
    p = np.full((n, 12, 12), np.nan)
    nis = np.full(n, np.nan)
    used = np.zeros(n)
    rej = np.zeros((n, c), bool)
    if cfg.ukf.consider_offsets == "auto":
        # offline, the consider term's cost is not a budget (a running stream's is: the Tracker's "auto"
        # is "start")
        cfg = cfg.replace(ukf={"consider_offsets": "all"})
    tr = Tracker(shot.coils, cfg, shot.noise_std)
    tr.offline = True                                # ([ukf] offset_states = auto: offline's rule)
    tr.lookahead = shot                              # (the start's offsets checked on the samples after it)
    est = tr.step_block(shot.time, shot.voltage)     # = Tracker.step sample by sample, to the bit
    # the last estimate of each sample (a restart publishes its samples again)
    last = est.index.size - 1 - np.unique(est.index[::-1], return_index=True)[1]
    k = est.index[last]
    x[k], p[k], nis[k], used[k], rej[k] = (est.state[last], est.covariance[last], est.nis[last],
                                           est.channels_used[last], est.rejected[last])
    if not tr.running:
        # a valid shot is never refused: the whole-record seed says why (its
        # UndeterminedShot names the failing condition), else the record ended first
        from .common import UndeterminedShot

        initial_state(shot, cfg, channels_of(shot, cfg))
        raise UndeterminedShot(shot.source, "voltage", "the causal filter never started: no sample before the "
                                                       "record's end gave a determined position fit")
    k0 = tr.init[0]
    processed = recovered_samples(k, est.valid[last], nis, used, [int(r) for r in tr.recoveries], n,
                                  int(cfg.ukf.divergence_window))
    run = FilterRun(x, p, np.full_like(x, np.nan), np.full_like(p, np.nan), nis, used, np.full(n, np.nan), rej,
                    processed, k0, tr.repairs)
    run.info.update({"init_sample": int(k0), "init_attempts": tr.attempts, "init_probes": tr.probes,
                     "auto_recoveries": len(tr.recoveries),
                     "auto_recovery_samples": ",".join(map(str, tr.recoveries)),
                     "auto_start": f"causal: seeded at sample {tr.init[0]} from the samples before it (tries every "
                                   f"{tr.retry} samples above "
                                   f"{EARLY_LEVEL if cfg.seed.start == 'batch' else tr.start_level:g} noise deviations"
                                   + (", also before the pre-trigger is complete)" if cfg.seed.start == "batch"
                                      else ")"),
                     "causal_clipped_samples": int(tr.meas.clipped.sum()),
                     "auto_consider_offsets": consider_said(tr, cfg.ukf.consider_offsets)})
    run.info.update({k: v for k, v in tr.start_info.items() if k not in ("init_sample", "init_offsets_cov")})
    got = tr.offset_states()
    if got is not None:
        run.info.update(offset_states_V=got[0], offset_states_std_V=got[1])
    return run, tr


def consider_said(tr: Tracker, mode: str) -> str:
    """What the published covariances of the Tracker's last start carry of
    the offsets' error (the track's ``auto_consider_offsets``).

    Parameters
    ----------
    tr : Tracker
        After its run: its offsets as states (``_aug``) or its consider term
        (``_cons``, None where none is in force).
    mode : str
        ``[ukf] consider_offsets`` as the run used it (``"all"`` or ``"start"``).

    Returns
    -------
    str
    """
    if tr._aug is not None:
        return ("none: the offsets are states of the filter (their error in its covariance; "
                "auto_offset_states)")
    if tr._cons is None:
        return ("none: no offsets' estimate with a std in force" if mode == "all" else
                "none: no batch start's or far-field-corrected offsets in force (the pre-trigger's mean "
                "taken as exact, its std in the noise)") + f" ([ukf] consider_offsets = {mode})"
    return ("every offsets' estimate's error in the published covariances, the pre-trigger's mean too "
            "([ukf] consider_offsets = all)" if mode == "all" else
            "only the batch start's and the far-field-corrected offsets' error in the published covariances "
            "([ukf] consider_offsets = start)")


kernel_cache.refresh(__name__)   # numba keys this module's cache on its own source only: drop it where its callees changed
