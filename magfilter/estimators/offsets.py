"""The offsets a quiet pre-trigger did not measure, decided once per shot
above the estimators: :func:`run_method <magfilter.estimators.run_method>`
asks :func:`shot_channels` for the channel analysis of the methods that
filter the whole record (rts, graph, fixedlag, and ukf where it does not
run causally) and hands it down; the estimators never decide the offsets
themselves (the first pass runs the graph, which runs the filter)."""

from __future__ import annotations

import warnings

import numpy as np

from ..config import Config
from ..data import MagfilterError, Shot
from ..health import channels_of
from ..preprocess import Channels

WHOLE_RECORD = ("ukf", "rts", "graph", "fixedlag")
"""Methods whose filter takes the first-pass offsets (ukf only where it is not causal)."""


def needs_first_pass(shot: Shot, cfg: Config, method: str) -> bool:
    """Whether ``method`` on ``shot`` filters the whole record with the
    channel analysis of :func:`shot_channels` (the causal ``ukf`` makes its
    own, from the samples it has seen)."""
    from . import ukf

    return method in WHOLE_RECORD and not (method == "ukf" and ukf.causal(shot, cfg))


def shot_channels(shot: Shot, cfg: Config):
    """The whole-record channel analysis (:func:`magfilter.health.channels_of`)
    with the first-pass offsets (:func:`first_pass_offsets`).

    Returns
    -------
    ch : Channels
    info : dict
        ``auto_offsets``: what was done.
    """
    return first_pass_offsets(shot, channels_of(shot, cfg), cfg)


def first_pass_offsets(shot: Shot, ch, cfg: Config):
    """DC offsets from the data where no quiet pre-trigger measured them, for
    the methods that cannot estimate them themselves (ukf, rts, fixedlag).

    The first pass is the batch factor graph with the offsets as variables
    (``[graph] calibrate = "offsets"``): every coil's offset is estimated
    jointly with the trajectory.  Where a pre-trigger measured them only at
    the noise floor, or where the far field predicted in the window (from
    the filters' start, :func:`~magfilter.preprocess.far_field_offsets`)
    exceeds one sample's noise on some coil (a record started near the
    array: a nearly constant far field passes the quiet test), they are
    first corrected for that far field, as the filters would use them, and
    the graph starts from those; its estimates are added to the offsets it
    was handed.  Other pre-triggers keep their offsets (no first pass).
    Measured on straight_yaw started 0.7 m out with offsets of 2 noise
    deviations: the graph's offsets are off by 0.2 deviations rms; medians of
    the UKF+RTS residuals (tried first) by 0.5-0.65 (the far field after the
    exit is not zero and the smoother is loose there).  A whole-record step,
    as the polarity check is: ``[health] offsets = "pretrigger"`` turns it
    off where strict causality matters.

    The first pass's estimate replaces the offsets and their std together
    (:meth:`~magfilter.preprocess.Channels.with_offsets`, ``offset_kind``
    ``first pass``); its std is :func:`first_pass_std`.  It is kept only if
    the UKF's innovation likelihood of the record rises, against the offsets
    the filters would use otherwise (the pre-trigger's less its far field,
    or none), both scored with the analysed noise, each from its pointwise
    seed.  Where one of those scores is not finite (its pointwise seed or
    filter run failed: no evidence for the other candidate), both are scored
    again from the filters' own starts
    (:func:`~magfilter.estimators.trajectory.start_state`, the batch start first)
    on the samples both runs cover; a candidate that cannot start the
    filter loses, and the analysed offsets stay where neither can.

    Returns
    -------
    ch : Channels
        A copy with the offsets in force (unchanged, or the pre-trigger's
        less the far field, when the first pass fails or does not raise the
        likelihood).
    info : dict
        ``auto_offsets``: what was done, naming the offsets in force.
    """
    # a pre-trigger that measured the offsets only at the noise floor (a
    # noise-free record: Channels.offsets_exact False) holds the far field,
    # whose bias the filters that take the offsets as exact cannot carry as
    # white noise (measured on straight_yaw far, clean, noise 0: fixedlag
    # coverage 0.32 with offset_std in the noise, 0.48 with the true error as
    # its std): the first pass estimates them too, about the pre-trigger's
    from . import kalman, trajectory
    from .graph import batch

    inexact = ch.offsets_measured and not ch.offsets_exact
    held = False
    raw = None
    if ch.offsets_measured and cfg.health.offsets == "auto":
        # the far field out of the pre-trigger's offsets first, from the filters' start
        from ..preprocess import FAR_FIELD_HELD, far_field_held, far_field_offsets

        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                k0, x0, p0 = trajectory.start_state(shot, ch, cfg, kalman.source_model(shot, cfg)[0])[:3]
            cff = far_field_offsets(shot, ch, k0, x0, p0)
        except (MagfilterError, np.linalg.LinAlgError, ValueError):
            cff = ch
        # a window that holds the far field as a level above one sample's
        # noise is no pre-trigger for the filters that take its offsets as
        # exact: a record started near the array, whose "quiet" window
        # :func:`~magfilter.preprocess.quiet` passes because a nearly
        # constant level has neither trend nor spread (tumbling started 0.7 m
        # out, 0.1 %: 28-29 samples holding 2.9 noise deviations rms of far
        # field; fixedlag 0.86 / 1.11 mm at coverage 0.31 / 0.21 on seeds 0-1,
        # with the window refused 0.27 / 0.19 mm at 0.98 / 1.00).  Far
        # starts' windows hold 0.02-0.13 deviations (complex_manoeuvre far
        # 0.1 %) and keep the pre-trigger's offsets.
        held = not inexact and far_field_held(cff) > FAR_FIELD_HELD
        if held:
            raw = ch
        if inexact or held:
            ch = cff
    if (ch.offsets_measured and not inexact and not held) or cfg.health.offsets != "auto":
        return ch, {"auto_offsets": f"{ch.offset_kind} (no first pass: "
                                    + ("a quiet pre-trigger measured them)" if ch.offsets_measured and not inexact
                                       else f"[health] offsets = {cfg.health.offsets})")}
    said = f"{ch.offset_kind} in force" if ch.offset_kind != "none" else "none in force (taken as zero)"
    sub = cfg.replace(health={"offsets": "pretrigger"}, graph={"calibrate": "offsets"})
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            tr = batch(shot, sub, ch=ch)
    except (MagfilterError, np.linalg.LinAlgError, ValueError, RuntimeError) as e:
        # said in offset_source too: rts's smoother then estimates them itself (Channels.offset_prior)
        import dataclasses

        return (dataclasses.replace(ch, offset_source=ch.offset_source + "; the first pass failed",
                                    first_pass_failed=True),
                {"auto_offsets": f"{said} (first pass failed: {e})"})
    # relative to the offsets handed to the graph
    d = np.nan_to_num(np.asarray(tr.info["offset_estimate_V"], float))
    # offset_samples stays 0: the graph's offset std is taken as a one-sample
    # error in the seed's integrated-field variance (claiming the graph's
    # own std made the seed over-confident: measured on straight_yaw started
    # 0.7 m out with offsets, rts 0.80 -> 0.60 mm and graph 1.37 -> 0.90 mm
    # without the claim); where the graph's own std exceeds one sample's
    # noise (offsets it knows are loose: late 1 % process-model seed 3, 1.2-1.8
    # deviations on coil 6) that std is carried instead
    gstd = np.asarray(tr.info.get("offset_std_V", np.full(len(d), np.nan)), float)
    std = np.fmax(first_pass_std(ch), np.where(np.isfinite(gstd), gstd, 0.0))
    new = ch.with_offsets(ch.offset + d, std, "first pass",
                          "first pass (graph offset variables)"
                          + (", the pre-trigger's at the noise floor" if inexact
                             else ", the pre-trigger's holding the far field" if held else ""))
    # keep them only if the UKF's innovation likelihood of the record says so,
    # less one unit per estimated offset (data-estimated offsets are weakly
    # determined on a late start: measured, they cost accuracy when the true
    # offsets are zero and win when they are not); both candidates with the
    # analysed noise (their stds would otherwise decide it).  Where the window
    # was called held, the raw pre-trigger's offsets are a third candidate:
    # the far field predicted from a start a few ms later can be far off
    # (late 1 % process-model seed 3: corrected offsets 12.5 deviations off,
    # the first pass's 1.40 rms, the raw window's 0.40); the best of the
    # rivals is what the first pass must beat, and what stays if it does not
    rivals = [ch] + ([raw] if raw is not None else [])
    cands = rivals + [new]
    scores = [_score(shot, cfg, cand, "pointwise") for cand in cands]
    penalty = float(np.sum(ch.usable(shot.voltage).any(axis=0)))
    best = int(np.argmax([r[0] for r in scores[:-1]]))
    gain = scores[-1][0] - scores[best][0] - penalty
    how = ""
    if not np.isfinite(gain):
        # one candidate's pointwise seed or filter run failed, which is no
        # evidence for the other's offsets (process-model campaign, 1 % noise,
        # started 0.7 m out, seed 21: the zero offsets' pointwise seed failed,
        # the first pass's scored, gain +inf; its offsets then refused every
        # batch start and the late pointwise seed started on a wrong solution,
        # rts 34x its bound, graph 32x; with the zero offsets the batch start
        # is accepted).  All are scored again as the filter would start, from
        # the earliest of the filters' own starts (start_state: the batch
        # start first), every candidate from that same state, on the samples
        # from it on (scored from the later start there were 7 samples on
        # late 1 % seed 3, and the wrong first pass won); one whose offsets
        # cannot start the filter at all loses
        pw = [r[0] for r in scores]
        starts = [_score(shot, cfg, cand, "filter") for cand in cands]
        ok = [i for i, r in enumerate(starts) if r[2] is not None]
        k = min((starts[i][1] for i in ok), default=0)
        if ok:
            first = min(ok, key=lambda i: starts[i][1])
            scores = [starts[i] if i == first or i not in ok
                      else _score(shot, cfg, cand, "filter", init=starts[first][3]) for i, cand in enumerate(cands)]
        tot = [float(np.nansum(r[2][k:])) if r[2] is not None else -np.inf for r in scores]
        best = int(np.argmax(tot[:-1]))
        gain = tot[-1] - tot[best] - penalty
        if all(r[2] is None for r in scores[:-1]) and scores[-1][2] is not None:
            gain = np.inf
        names = ["analysed"] + (["raw pre-trigger's"] if raw is not None else []) + ["first pass's"]
        how = ((" (the pointwise seeds scored " + " / ".join(f"{v:.3g}" for v in pw)
                + f": scored from the filters' own starts on samples {k}-, all from the earliest start)")
               if np.isfinite(gain) else
               " (a candidate's pointwise seed failed; scored from the filters' own starts: "
               + ("neither starts)" if not ok else "only the " + " and ".join(names[i] for i in ok) + " start)"))
        rival_ok = scores[best][2] is not None
    else:
        rival_ok = True
    if raw is not None:
        how += (" (rivals: the pre-trigger's offsets less the far field, and as measured; "
                + ("less the far field" if best == 0 else "as measured") + " scored higher)")
    if not gain > 0:
        kept = rivals[best] if rival_ok else ch
        if kept is not ch:
            said = f"{kept.offset_kind} in force (as measured: the far field predicted in the window scored lower)"
        return kept, {"auto_offsets": f"{said}: the first-pass offsets did not raise the UKF likelihood "
                                      f"(by {gain:.3g} after the {penalty:.0f}-offset penalty{how})"}
    new.offset_source += f" (log-likelihood +{gain:.3g})"
    return new, {"auto_offsets": f"first pass: graph with the offsets as variables (UKF log-likelihood "
                                 f"+{gain:.3g} after the {penalty:.0f}-offset penalty{how})"}


def _score(shot: Shot, cfg: Config, ch, start: str,
           init: tuple | None = None) -> tuple[float, int, np.ndarray | None, tuple | None]:
    """The UKF's innovation log-likelihood of the record with the channel
    analysis ``ch`` (its noise as analysed), less ``gate^2 / 2`` per
    rejected channel, for :func:`first_pass_offsets`.

    Parameters
    ----------
    shot : Shot
    cfg : Config
    ch : Channels
        The candidate offsets.
    start : {"pointwise", "filter"}
        Start from the pointwise seed
        (:func:`~magfilter.estimators.seed.initial_state`) or as the filter
        does (:func:`~magfilter.estimators.trajectory.start_state`).
    init : tuple, optional
        ``(k0, x0, p0)`` to start from instead (another candidate's start:
        every candidate scored from the same state).

    Returns
    -------
    score : float
        The sum from the start on; ``-inf`` where the start or the run fails.
    k0 : int
        The start's sample (0 on failure).
    per_sample : (N,) array or None
        Each sample's term (0 before the start); None on failure.
    init : tuple or None
        The ``(k0, x0, p0)`` started from; None on failure.
    """
    from . import kalman, trajectory
    from .seed import initial_state

    u = cfg.ukf
    qa, qd = float(cfg.model.q_accel), float(cfg.model.q_dipole)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            if init is None:
                init = (initial_state(shot, cfg, ch)[:3] if start == "pointwise"
                        else trajectory.start_state(shot, ch, cfg, kalman.source_model(shot, cfg)[0])[:3])
            run = kalman.run_filter(shot, qa, qd, init, ch, u.alpha, u.beta, u.kappa, u.gate, u.backend)
    except (MagfilterError, np.linalg.LinAlgError, ValueError):
        return -np.inf, 0, None, None
    k0 = max(int(init[0]), 0)
    seen = np.zeros(shot.n_samples, bool)
    seen[k0:] = True
    rejected = np.asarray(run.rejected).reshape(shot.n_samples, -1).sum(axis=1)
    per = np.where(seen, np.nan_to_num(np.asarray(run.loglik, float)) - 0.5 * u.gate ** 2 * rejected, 0.0)
    return trajectory.innovation_loglik(run, seen, u.gate), k0, per, tuple(init)


def first_pass_std(ch: Channels) -> np.ndarray:
    """(C,) V: the std of the first pass's offsets: one sample's noise,
    ``noise / sqrt(max(offset_samples, 1))``, the error the seed's
    integrated field already counted them as (the graph's own posterior std
    is over-confident, see
    :meth:`~magfilter.preprocess.Channels.offset_prior`).

    Parameters
    ----------
    ch : Channels
        The channel analysis the first pass ran on.
    """
    return ch.noise / np.sqrt(max(int(ch.offset_samples), 1))
