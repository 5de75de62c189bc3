"""The offsets a quiet pre-trigger did not measure, decided once per shot
above the estimators: :func:`run_method <magfilter.estimators.run_method>`
asks :func:`shot_channels` for the channel analysis of the methods that
filter the whole record (rts, graph, fixedlag, and ukf where it does not
run causally) and hands it down; the estimators never decide the offsets
themselves (the first pass runs the graph, which runs the filter)."""

from __future__ import annotations

import numpy as np

from ..config import Config
from ..data import MagfilterError, Shot
from ..health import channels_of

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
    import dataclasses
    import warnings

    # a pre-trigger that measured the offsets only at the noise floor (a
    # noise-free record: Channels.offsets_exact False) holds the far field,
    # whose bias the filters that take the offsets as exact cannot carry as
    # white noise (measured on straight_yaw far, clean, noise 0: fixedlag
    # coverage 0.32 with offset_std in the noise, 0.48 with the true error as
    # its std): the first pass estimates them too, about the pre-trigger's
    inexact = ch.offsets_measured and not ch.offsets_exact
    if (ch.offsets_measured and not inexact) or cfg.health.offsets != "auto":
        return ch, {"auto_offsets": "pretrigger" if ch.offsets_measured else "none (not measured)"}
    from .graph import batch

    sub = cfg.replace(health={"offsets": "pretrigger"}, graph={"calibrate": "offsets"})
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            tr = batch(shot, sub)
    except (MagfilterError, np.linalg.LinAlgError, ValueError, RuntimeError) as e:
        # said in offset_source too: rts's smoother then estimates them itself (Channels.offset_prior)
        return (dataclasses.replace(ch, offset_source=ch.offset_source + "; the first pass failed",
                                    first_pass_failed=True),
                {"auto_offsets": f"none (first pass failed: {e})"})
    # relative to the offsets handed to the graph (its filter takes the far
    # field out of a pre-trigger's first: far_field_offsets)
    d = np.nan_to_num(np.asarray(tr.info["offset_estimate_V"], float)
                      - np.asarray(tr.info.get("auto_offsets_far_field_V", 0.0), float))
    # offset_samples stays 0: the graph's offset std is taken as a one-sample
    # error in the seed's integrated-field variance (claiming the graph's
    # own std made the seed over-confident: measured on straight_yaw started
    # 0.7 m out with offsets, rts 0.80 -> 0.60 mm and graph 1.37 -> 0.90 mm
    # without the claim)
    new = dataclasses.replace(ch, offset=ch.offset + d, offset_source="first pass (graph offset variables)"
                              + (", the pre-trigger's at the noise floor" if inexact else ""), offsets_from_data=True)
    # keep them only if the UKF's innovation likelihood of the record says so,
    # less one unit per estimated offset (data-estimated offsets are weakly
    # determined on a late start: measured, they cost accuracy when the true
    # offsets are zero and win when they are not)
    from . import ukf
    from .seed import initial_state

    u = cfg.ukf
    qa, qd = float(cfg.model.q_accel), float(cfg.model.q_dipole)
    ll = []
    for cand in (ch, new):
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                init = initial_state(shot, cfg, cand)[:3]
                run = ukf.run_filter(shot, qa, qd, init, cand, u.alpha, u.beta, u.kappa, u.gate,
                                     u.backend)
            seen = np.zeros(shot.n_samples, bool)
            seen[max(init[0], 0):] = True
            ll.append(float(np.nansum(run.loglik[seen])) - 0.5 * u.gate ** 2 * float(run.rejected.sum()))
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

