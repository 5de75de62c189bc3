"""The whole-trajectory Gauss-Newton smoother (:func:`trajectory_smooth`) with the record's rules it applies
(where the signal ends, the tail, the source's shape, the rest at the end), the backward extension before a
filter's seed (:func:`extend_backward`), the divergence watch's figures, and the batch start built on the
smoother (:class:`BatchStart`, :func:`start_state`) that seeds the whole-record filter and the running
Tracker.

Built on :mod:`magfilter.estimators.kalman`; used by :mod:`magfilter.estimators.ukf` (and the graph).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from scipy.stats import chi2

from ..config import Config
from ..data import Shot
from ..health import channels_of
from ..models import Q_DIPOLE_POINT_FLOOR, process_noise, state_scale, transition, transitions
from ..physics import SHAPE_ORDERS, SHAPE_PRIOR, SHAPE_SCALE, Measurement, c3_floor, shape_vector
from .filter_kernels import FilterRun, measure_states
from .kalman import (
    filter_options,
    measurement_jacobians,
    offsets_sensitivity,
    run_filter,
    source_model,
    whiten,
    whitened_kernel,
)
from .seed import initial_state
from .smoothing import parameter_response, rts_covariance, rts_gains, rts_smooth, window_gains

STRONG = 20.0
"""Whitened voltage above which a sample counts as seeing the projectile
(:func:`trajectory_smooth`'s cut of the record's tail)."""

SIGNAL_CUTS = ("strong", "left")
"""Where the smoothers may cut the record after the signal (where
:attr:`Channels.cut_after_signal <magfilter.preprocess.Channels.cut_after_signal>`
says so), the ``[ukf] signal_cut`` (rts) and ``[graph] signal_cut`` options:
``"strong"``, after the last sample over :data:`STRONG` deviations;
``"left"``, at the later of that sample and the one where the RTS track has
left the array (:func:`signal_cut`)."""

LEFT_STD = 2.0
"""Position deviations by which the RTS track must lie outside the coils'
bounding box (on some axis) to count as having left the array
(:func:`signal_cut`, rule ``"left"``)."""


def signal_cut(shot: Shot, level: np.ndarray, first: int, x: np.ndarray | None = None,
               p: np.ndarray | None = None, rule: str = "strong") -> tuple[int | None, str]:
    """The first sample the cut after the signal leaves out, and why.

    With ``rule`` ``"strong"`` (or no covariance given) it is the
    sample after the last one from ``first`` on whose whitened voltage
    exceeds :data:`STRONG` on some channel.  With ``"left"`` it is moved
    later, to the sample after the last one where the track ``x``, ``p``
    (the RTS pass's) may still be inside the coils' bounding box (its
    position within :data:`LEFT_STD` deviations of it on every axis), but
    no later than the sample after the last one over :data:`TAIL_SEEN`
    deviations: where the strong samples end inside the array (1 % noise on
    sand_target and tumbling late), the samples up to the exit are kept;
    elsewhere the cut is unchanged.

    Parameters
    ----------
    shot : Shot
    level : (N,) array
        Largest whitened voltage over the channels, per sample.
    first : int
        First sample of the smoothed track.
    x, p : (N, 12), (N, 12, 12) arrays, optional
        The RTS track and its covariance (NaN where it has none).
    rule : {"strong", "left"}
        The ``signal_cut`` option (:data:`SIGNAL_CUTS`).

    Returns
    -------
    cut : int or None
        None where no sample after ``first`` exceeds :data:`STRONG`.
    said : str
        The rule and where it cut (for the track's after-signal text).
    """
    if rule not in SIGNAL_CUTS:
        raise ValueError(f"signal_cut {rule!r} is not one of {SIGNAL_CUTS}")
    strong = np.flatnonzero(level > STRONG)
    if not strong.size or strong[-1] + 1 <= first:
        return None, f"signal_cut = {rule}: no sample over {STRONG:g} deviations after sample {first}"
    cut = int(strong[-1]) + 1
    said = f"signal_cut = {rule}: the last sample over {STRONG:g} deviations is {cut - 1}"
    if rule != "left":
        return cut, said
    if x is None or p is None:
        return cut, said + "; no covariance of the RTS track given: cut after it"
    pos = shot.coils.position
    with np.errstate(invalid="ignore"):
        sd = np.sqrt(np.abs(np.einsum("nii->ni", p[:, :3, :3])))
        inside = np.all((x[:, :3] + LEFT_STD * sd >= pos.min(axis=0))
                        & (x[:, :3] - LEFT_STD * sd <= pos.max(axis=0)), axis=1)
    inside[:first] = False
    seen = np.flatnonzero(level > TAIL_SEEN)
    k = np.flatnonzero(inside)
    if not k.size:
        return cut, said + "; the RTS track is never within the coils' box: cut after it"
    exit_, cap = int(k[-1]) + 1, int(seen[-1]) + 1
    left = max(cut, min(exit_, cap))
    return left, said + (f"; the RTS track leaves the coils' box ({LEFT_STD:g} std) at sample {exit_}, the last "
                         f"sample over {TAIL_SEEN:g} deviations is {cap - 1}: cut at sample {left}")


TAIL_SEEN = 5.0
"""Whitened voltage above which a sample counts as seeing the projectile
where :func:`trajectory_smooth` cuts the tail because, kept, it pulled
offsets a pre-trigger measured (:func:`tail_contradicts`): lower than
``STRONG``, so that a record whose signal stays at 6-16 deviations after
its strongest samples keeps them (tests/test_smoother_offsets.py's
process-model shots); the far field after the exit falls below it (at 3
complex_manoeuvre far keeps its tail's bias: 0.333 mm at coverage 0.79)."""

EXTRA_PASSES = 6
"""Gauss-Newton passes :func:`trajectory_smooth` adds at most, with the
offsets as unknowns on a record whose noise is at its floor (noise-free),
while the last pass moved an offset by more than half its posterior
deviation.  Measured on straight_yaw far clean: noise-free, 2 passes 0.049
mm at coverage 0.90, 8 passes 0.015 mm at 1.00 (the pre-trigger's far field
biased its offsets by ~1 floor deviation); at 0.1 % the extra passes moved
the offsets as much but the RMSE by 0.05 % (0.2083 -> 0.2082 mm) at three
times the CPU, so they are not run there."""

CONVERGED_DROP = 1.0
"""Cost drop (:func:`trajectory_cost`'s units, twice a negative
log-likelihood: chi-square units) of a Gauss-Newton pass of
:func:`trajectory_smooth` with ``converge`` below which the passes have
converged (:func:`passes_converged`).  Why 1: a full Gauss-Newton step
``d`` lowers the linearised cost by ``d' P^-1 d`` (``P`` the pass's
posterior covariance), the step's squared length in posterior deviations,
so a drop of at most 1 says the last pass moved the trajectory by less
than one posterior deviation jointly.  Absolute, not relative to the cost:
the cost grows with the record's samples, not with the distance to the
fixed point.  Not 0.1: the rows measured that converge stop at drops of
0.0-0.1 (late 1 % seeds 1, 9; afrl_projectile 25 kHz 0.1 % multipole
0.043), 0.10-0.23 (four hard_records late cells) but also 0.52 and 0.89
(sand_poncelet ten 1 % and sand_target far 1 %, seed 0), which a smaller
value would pass on.  Measured on late 1 % process-model seed 3, draw 1
(``bound_many.py``): the default two passes stopped at cost 679097 -> 4887
-> 1653 (52 mm at coverage 0.00, the last pass's innovations 2.25 a
channel: its linearisation did not hold there); passed on until a drop
below 1, 1326.7 after 6 passes (6.3 mm at coverage 1.00).  On built-in
0.1 % shots the cost creeps to the cap, still falling by 1.1-9.7 at the
last pass (five measured: straight_yaw 50 kHz and far, sand_target far,
tumbling far, complex_manoeuvre far), and their RMSE moves by -5 % to +20 %
(tumbling; bound_gap.md session 17, s17gnmend): so the passes go on only
where the configured ones ended far from their fixed point
(:data:`FAR_DROP_RATIO`)."""


FAR_DROP_RATIO = 0.25
"""Fraction of the cost above which the last of :func:`trajectory_smooth`'s
configured Gauss-Newton passes (with ``converge``: rts's) lowered it by so
much that the passes ended far from their fixed point
(:func:`far_from_fixed_point`), and pass on to :data:`CONVERGED_DROP`.
Why a fraction: the configured passes' last drop, on the cost it left,
separates a linearisation that did not hold from the slow creep of the
offsets / model-error floor.  Measured (bound_gap.md session 17, s17gn and
s17gnmend2): late 1 % process-model seed 3, draw 1, 4887 -> 1653, drop 1.96
of the cost (52 mm at coverage 0.00; passed on, 1326.7 after 6 passes, 6.3
mm at 1.00); the built-in 0.1 % rows whose cost creeps to the cap with
their RMSE moving by -5 % to +20 %: tumbling far 0.0283, straight_yaw far
0.0057, straight_yaw 50 kHz 0.0037, sand_target far 0.0013 (1 % rows
1e-4, and below :data:`CONVERGED_DROP`).  0.25 is 7.8x below seed 3 and
8.8x above tumbling (the gap between them 69x).  complex_manoeuvre far
0.1 % s0 is also far by it (208958 -> 49780, 3.2): passed on, it keeps
its tail and gains 5 % (0.1803 -> 0.1714 mm)."""


def far_from_fixed_point(before: float, after: float) -> bool:
    """Whether a Gauss-Newton pass that took the cost from ``before`` to
    ``after`` lowered it by more than :data:`FAR_DROP_RATIO` of ``after``
    (and by more than :data:`CONVERGED_DROP`): asked of the last
    configured pass of :func:`trajectory_smooth` with ``converge``."""
    drop = before - after
    return bool(drop > CONVERGED_DROP and drop > FAR_DROP_RATIO * abs(after))


def passes_converged(costs: list[float], stalled: bool, configured: int | None = None) -> tuple[bool, str]:
    """Whether :func:`trajectory_smooth`'s Gauss-Newton passes converged
    (the last accepted pass lowered the cost by at most
    :data:`CONVERGED_DROP`, or no further pass lowered it), and what the
    track says about it (``auto_smoother_passes``).

    Parameters
    ----------
    costs : list of float
        The cost before the passes, then after each accepted pass.
    stalled : bool
        Whether the passes stopped because a pass (halved three times) did
        not lower the cost.
    configured : int, optional
        The configured passes (``passes`` of the last stage): where all of
        them were accepted and the last did not end far from the fixed
        point (:func:`far_from_fixed_point`), the passes stopped there, and
        the words say so.

    Returns
    -------
    converged : bool
        False where the passes stopped (at their cap, :data:`EXTRA_PASSES`
        beyond the configured ones) with the cost still falling by more
        than :data:`CONVERGED_DROP`.  Not a refusal: refusing them (the
        first RTS pass kept) lost straight_yaw 0.1 % at 50 kHz, whose cost
        falls slowly but steadily (641826 -> 10367 -> ... -> 10142 -> 10139.6
        in 8 passes, the first RTS pass's track 60x the cost).
    said : str
    """
    done = len(costs) - 1
    drops = ", ".join(f"{c:.6g}" for c in costs)
    if done == 0:
        return True, f"no pass lowered the cost ({costs[0]:.6g})"
    drop = costs[-2] - costs[-1]
    if configured and done >= configured:
        k = len(costs) - 1 - (done - configured)      # index of the cost after the last configured pass
        before, after = costs[k - 1], costs[k]
        ratio = (before - after) / abs(after) if after else float("inf")
        if not far_from_fixed_point(before, after):
            if done > configured:
                # passed on by the offsets' (noise-free) or the shape's rule, not by this one
                return True, (f"{done} passes (the configured {configured} ended near their fixed point: the last "
                              f"lowered the cost by {before - after:.3g}, {ratio:.3g} of it <= {FAR_DROP_RATIO:g}; "
                              f"the offsets or the shape still moving passed on, the last by {drop:.3g}; costs "
                              f"{drops})")
            if drop > CONVERGED_DROP:
                return True, (f"{done} passes, the configured ones: they ended near their fixed point (the last "
                              f"lowered the cost by {drop:.3g}, {ratio:.3g} of it <= {FAR_DROP_RATIO:g}), not "
                              f"passed on; costs {drops}")
            lead = ""                     # converged within the configured passes: the words below
        else:
            lead = (f"the configured {configured} ended far from their fixed point: the last lowered the cost by "
                    f"{before - after:.3g}, {ratio:.3g} of it > {FAR_DROP_RATIO:g}; passed on, ")
    else:
        lead = ""
    if drop <= CONVERGED_DROP:
        return True, (f"converged after {done} passes ({lead}the last lowered the cost by {drop:.3g} <= "
                      f"{CONVERGED_DROP:g}; costs {drops})")
    if stalled:
        return True, (f"{done} passes ({lead}stopped where no further pass lowered the cost, the last by "
                      f"{drop:.3g}; costs {drops})")
    return False, (f"not converged after {done} passes, the cap ({lead}the last still lowered the cost by "
                   f"{drop:.3g} > {CONVERGED_DROP:g}; costs {drops}): the last pass kept")


WEAK = 0.3
"""Model voltage (noise deviations) below which, on every channel, a sample
is left out of the trajectory smoother's Gauss-Newton passes."""


def _whitened_voltages(shot: Shot, ch, x: np.ndarray, source: Measurement | None) -> np.ndarray:
    """Whitened model voltages (N, C) of SI states (N, 12), by the filter's
    measurement model (``source``; None: the point dipole)."""
    model, params, src = whitened_kernel(shot, ch, source)
    xs = np.ascontiguousarray(x, dtype=float)
    h = np.empty((xs.shape[0], shot.coils.position.shape[0]))
    measure_states(model, xs, params, src, h)
    return h


def trajectory_cost(shot: Shot, ch, x: np.ndarray, first: int, q_accel: float, q_dipole: float,
                    source: Measurement | None = None, zmask: tuple | None = None) -> float:
    """Negative log-likelihood (up to a constant, times 2) of a trajectory
    from sample ``first``: the whitened residuals of the usable channels
    (``zmask``'s, default the channel analysis's) plus the process-noise
    terms ``|Q_k^-1/2 (x_{k+1} - F_k x_k)|^2`` (in the state's scaled
    coordinates); the cost :func:`trajectory_smooth`'s Gauss-Newton passes
    lower."""
    z, mask = whiten(shot, ch) if zmask is None else zmask
    xs = np.ascontiguousarray(x[first:], dtype=float)
    h = _whitened_voltages(shot, ch, xs, source)
    meas = float(np.sum(np.where(mask[first:], (z[first:] - h) ** 2, 0.0)))
    s = state_scale(xs[int(np.argmax(np.linalg.norm(xs[:, 6:9], axis=1)))])
    f, q = transitions(shot.time[first:], q_accel, q_dipole)
    r = (xs[1:] - np.einsum("nij,nj->ni", f, xs[:-1])) / s
    lq = _scaled_cholesky(shot.time[first:], q, s)
    w = np.linalg.solve(lq, r[..., None])[..., 0]
    return meas + float(np.sum(w ** 2))


def _scaled_cholesky(times: np.ndarray, q: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Cholesky factors of the scaled process noise ``q_k / (s s^T)`` of the
    steps of ``times`` (``q`` from :func:`transitions`), factorised once per
    distinct step (equal steps give equal matrices, so equal factors: the
    same numbers as factorising each, at a fraction of the cost on a
    uniform time axis)."""
    if q.shape[0] != len(times) - 1:
        raise ValueError(f"{q.shape[0]} process-noise matrices for {len(times) - 1} steps")
    _, first, inverse = np.unique(np.diff(np.asarray(times, float)), return_index=True, return_inverse=True)
    return np.linalg.cholesky(q[first] / np.outer(s, s)[None])[inverse.reshape(-1)]


def _process_whitened(xs: np.ndarray, f: np.ndarray, lq: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Whitened process residuals ``L_q^-1 (x_{k+1} - F_k x_k) / s`` of a
    trajectory (M, 12): (M-1, 12) (``lq`` the Cholesky factors of the scaled
    process noise, ``s`` the state scale)."""
    r = (xs[1:] - np.einsum("nij,nj->ni", f, xs[:-1])) / s
    return np.linalg.solve(lq, r[..., None])[..., 0]


def smoother_offset_prior(ch, cfg: Config) -> tuple[np.ndarray | None, str]:
    """Prior std (C,), in noise deviations, of each coil's offset correction
    as an unknown of :func:`trajectory_smooth`, and where it comes from:
    :meth:`Channels.offset_prior <magfilter.preprocess.Channels.offset_prior>`
    with the wide ``[ukf] offset_prior`` (the graph's offset variables take
    the same, with ``[graph] offset_prior``).  (Measured,
    ``smoother_offsets.md``: the smoother's offsets alone, with the wide
    prior about zero, lose to the first pass on late starts, and on late
    starts with zero offsets they cost 0.178 -> 0.212 mm.)

    Parameters
    ----------
    ch : Channels
    cfg : Config
    """
    return ch.offset_prior(float(cfg.ukf.offset_prior))


def trajectory_smooth(shot: Shot, ch, x: np.ndarray, first: int, q_accel: float, q_dipole: float, cfg: Config,
                      source: Measurement | None = None, passes: int = 2, p: np.ndarray | None = None,
                      offsets: bool = False, shape: Measurement | None = None, shape_test: bool = False,
                      offset_prior: np.ndarray | None = None, rest: int | None = None, tail: str = "test",
                      rest_model: str = "cut", converge: bool | str = False, passes_said: dict | None = None
                      ) -> tuple[np.ndarray, np.ndarray, FilterRun | None]:
    """Gauss-Newton on the whole trajectory from sample ``first``: each pass
    linearises every measurement about the current trajectory ``x`` and runs
    the linear Kalman filter and RTS smoother from a diffuse prior at
    ``first`` (:data:`magfilter.bounds.DIFFUSE` state scales squared, so
    the seed's covariance is not counted on top of the samples it was fitted
    from), which is one Gauss-Newton step towards the maximum-likelihood
    trajectory; ``passes`` such steps.  A step that raises
    :func:`trajectory_cost` is halved (up to three times) and, if it still
    does, the passes stop there (with the last accepted trajectory).
    Samples where the starting trajectory's model voltage is below 0.3 noise
    deviation (:data:`WEAK`) on every channel are left out (they carry next to no
    information, and linearised about a trajectory far from the truth, as in
    a record's long tail after the array, they would pull it away).

    With ``offsets``, every coil's constant offset correction ``u_c`` (noise
    deviations, on top of the channels' offsets) is a shot-level unknown of
    the same Gauss-Newton step, with the prior 0 +- :func:`smoother_offset_prior`
    (a pre-trigger mean's ``1/sqrt(n)``, or the wide ``[ukf] offset_prior``
    about the first pass's estimates; none, and the offsets stay fixed, where
    neither estimated them).
    The linearised problem is linear in the trajectory and the offsets
    jointly, so they are eliminated exactly: the smoother's answer is
    affine in the measurements, ``X(u + d) = X(u) + S d``, with the response
    ``S`` (N, 12, C) from one linear pass with a C-column right-hand side
    over the pass's own gains (:func:`parameter_response`; the base run's
    gated channels left out; it equals one gate-free smoother run per coil
    with that coil's measurements lowered by one deviation, to rounding,
    which it replaced); the profile cost in ``d``
    (measurement residuals ``r - (I + H S) d``, ``H S`` by the secant of
    the model voltages from the new trajectory along the response, process residuals and the prior) is a C-unknown least
    squares, whose inverse normal matrix is the offsets' posterior
    covariance ``Sigma``; the position covariance then carries it,
    ``P + S Sigma S^T``.  While a pass moves an offset by more than half
    its posterior deviation on a noise-free record (noise at its floor), up
    to :data:`EXTRA_PASSES` more passes are run.
    The offsets that the data leave uncertain are
    thus neither taken as exact (the pre-trigger's mean of ~100 samples has
    a 0.1-deviation error, enough to make the bands over-confident on a
    long array) nor left out.

    With ``shape`` (a :class:`~magfilter.physics.Measurement` of the coils),
    the axial multipole's shape coefficients ``c_3, c_4, c_5``
    (:data:`~magfilter.physics.SHAPE_ORDERS`, scaled by ``SHAPE_SCALE``,
    prior 0 +- ``SHAPE_PRIOR``, ``c_2 = 0``: the position is the body's
    magnetic centre) are shot-level unknowns of the same passes, by the same
    elimination: their Jacobian columns are the multipole's terms
    (:func:`~.kalman.measurement_jacobians`), re-linearised every pass, and the
    passes use the multipole with the current coefficients; up to
    :data:`EXTRA_PASSES` more passes while a coefficient moves by more than
    half its posterior deviation.  With ``shape_test`` the passes use
    ``source`` (the dipole) and then the score test of the multipole at
    their solution decides (:func:`_shape_score`); if it asks for the
    multipole, the test's step is the first of ``passes`` more with the
    shape estimated.

    Parameters
    ----------
    shot : Shot
    ch : Channels
    x : (N, 12) array
        Starting trajectory (finite from ``first`` on), e.g. the RTS track.
    first : int
        First sample of the smoothed trajectory.
    q_accel, q_dipole : float
    cfg : Config
    source : Measurement, optional
        The filter's measurement model.
    passes : int
    p : (N, 12, 12) array, optional
        Covariance of ``x``, returned when no step is accepted.
    offsets : bool
        Estimate the coils' offsets jointly (``[ukf] smoother_offsets =
        "variables"`` in :func:`~.ukf.track`).
    shape : Measurement, optional
        The coils (and quadrature) of the multipole whose shape
        coefficients are estimated jointly.
    shape_test : bool
        Estimate them only if the score test at the dipole's solution asks
        for the multipole (``[model] source = "auto"``).
    offset_prior : (C,) array, optional
        With ``offsets``: the offsets' prior std (noise deviations) instead
        of :func:`smoother_offset_prior`'s (the causal batch start's, where
        nothing measured them: :class:`BatchStart`).
    rest : int, optional
        Samples from ``rest`` on are left out of the Kalman passes, as the
        weak ones are: the projectile at rest (:func:`rest_cut`).
    rest_model : {"cut", "hold"}
        With ``rest``: ``"cut"`` leaves those samples out altogether (the
        track there is the motion model's prediction); ``"hold"`` is the
        rest model (:func:`hold_at_rest`): from ``rest`` on the state is
        held (velocity and moment rate pinned at zero by a pseudo-measurement
        at ``rest``), and as a magnet at rest induces nothing, the samples'
        voltages measure the coils' offsets alone (:func:`rest_offsets`),
        which enter the offsets' elimination and the cost; where the offsets
        are not unknowns (``offsets`` false, or no column to estimate) those
        samples are left out altogether.  The cost that accepts or halves a
        pass (its ``total``) counts the samples at rest but not the
        pseudo-measurement's own term, so a pass's cost comparison does not
        see the hold (harmless while its std, :data:`REST_PSEUDO_STD`, is
        1e-4 of the scale).
    tail : {"test", "cut"}
        Where the offsets are unknowns and a pre-trigger measured them: with
        ``"test"`` the passes take the whole record, and are made again with
        ``"cut"`` (the record's tail after the signal left out, below
        :data:`TAIL_SEEN` deviations) where the offsets they give contradict
        the pre-trigger's (:func:`tail_contradicts`).
    converge : bool or "always"
        Where the last configured pass lowered the cost by more than
        :data:`FAR_DROP_RATIO` of it (:func:`far_from_fixed_point`: they
        ended far from their fixed point), pass on (up to
        :data:`EXTRA_PASSES` more) while the last pass lowered the cost by
        more than :data:`CONVERGED_DROP`; elsewhere the configured passes
        stand, as without it (:func:`passes_converged`; rts's passes in
        :func:`~.ukf.track`).  ``"always"``: pass on to
        :data:`CONVERGED_DROP` wherever the configured passes end (rts's
        passes from before the trigger, :func:`passes_from`: their cost
        holds the long stretch of weak samples, so a drop far from the
        fixed point is a small part of it: late 1 % process-model seed 0
        draw 2, 4933 -> 4687, 0.05 of the cost, stopped there 1.33x the
        bound at coverage 0.00, passed on 0.59x at 1.00).
    passes_said : dict, optional
        With ``converge``: receives ``auto_smoother_passes``, what was
        decided (also where no pass was accepted and no run is returned).

    Returns
    -------
    x, p : (N, 12), (N, 12, 12) arrays
        NaN before ``first``.
    run : FilterRun or None
        The last accepted pass's forward run (linearised about the previous
        trajectory); None if no step was accepted.  With ``offsets``, its
        ``info`` holds ``auto_smoother_offsets`` (what was done),
        ``smoother_offset_V`` and ``smoother_offset_std_V`` (C,) (the
        corrections added to the channels' offsets, and their posterior
        std; NaN for coils without usable samples).  With ``shape``:
        ``shape_c3`` .. ``shape_c5`` and their ``_std`` (m^(l-1)) and
        ``source_model`` when the shape was estimated; with ``shape_test``
        the test's ``auto_source_model``, ``auto_source_score``,
        ``auto_source_threshold`` and its one-step estimates.  Where the
        tail is tested, ``auto_smoother_tail`` says what was done and
        ``smoother_tail_chi2`` the offsets' statistic with the tail.
    """
    from ..bounds import DIFFUSE

    opts = dict(filter_options(cfg), update="iekf", iterations=1)
    p = np.full((shot.n_samples, 12, 12), np.nan) if p is None else p
    run = None
    z, mask = whiten(shot, ch)
    weak = np.ones(shot.n_samples, bool)
    weak[first:] = np.max(np.abs(_whitened_voltages(shot, ch, x[first:], source)), axis=1) < WEAK
    if rest is not None:
        weak[rest:] = True               # at rest: noise only (rest_cut)
    held = rest is not None and rest_model == "hold"
    if held:
        # the rest model: the samples at rest measure the offsets (h = 0 there), the state is held
        rest_n, rest_sum, rest_sq = rest_offsets(z, mask, rest)
        x = held_start(x, rest)
    mask = mask & ~weak[:, None]
    nc = z.shape[1]
    sig, why = smoother_offset_prior(ch, cfg)
    if offset_prior is not None:
        sig, why = np.asarray(offset_prior, float), "the caller's"
    x_in, p_in = x, p
    # the tail is tested where the offsets are unknowns with a pre-trigger's prior (not the caller's)
    tested_tail = offsets and sig is not None and offset_prior is None and not ch.cut_after_signal
    if tested_tail and tail == "test":
        seen = np.flatnonzero(np.max(np.abs(np.where(mask, z, 0.0)), axis=1) > TAIL_SEEN)
        tested_tail = bool(seen.size) and seen[-1] + 1 > first and bool(mask[seen[-1] + 1:].any())
    tail_cut = 0
    signal_end = None                    # the first sample the cut after the signal leaves out
    cut_said = None                      # signal_cut's rule and where it cut
    if ch.cut_after_signal or (tested_tail and tail == "cut"):
        # the graph's rule (Channels.cut_after_signal: offsets not a pre-trigger's, or noise at the
        # floor): after the last sample where some channel sees the projectile (STRONG deviations),
        # the weak far field is confounded with the offsets, so those samples are left out
        # (measured on complex_manoeuvre late with offsets).  Where a pre-trigger measured them the
        # tail is left out (below TAIL_SEEN) only where, kept, it contradicted them (tail_contradicts)
        zmax = np.max(np.abs(np.where(mask, z, 0.0)), axis=1)
        if ch.cut_after_signal:
            # STRONG, or the RTS track's exit from the array where later (signal_cut)
            end, cut_said = signal_cut(shot, zmax, first, x_in, p_in, rule=cfg.ukf.signal_cut)
        else:
            strong = np.flatnonzero(zmax > TAIL_SEEN)
            end = int(strong[-1]) + 1 if strong.size and strong[-1] + 1 > first else None
        if end is not None:
            tail_cut = int(np.sum(mask[end:].any(axis=1)))
            signal_end = end if ch.cut_after_signal and tail_cut else None
            mask = mask.copy()
            mask[end:] = False
    cols = np.flatnonzero(mask[first:].any(axis=0)) if offsets and sig is not None else np.zeros(0, int)
    u = np.zeros(nc)
    u_std = np.full(nc, np.nan)
    ns = SHAPE_ORDERS.size if shape is not None else 0
    cs = np.zeros(ns)                   # the scaled shape coefficients (c / SHAPE_SCALE)
    cs_cov = np.full((ns, ns), np.nan)
    estimating = shape is not None and not shape_test
    test_info: dict = {}

    def src_of(ct: np.ndarray) -> Measurement | None:
        return shape.as_multipole(shape_vector(ct)) if estimating else source

    def total(xt: np.ndarray, ut: np.ndarray, ct: np.ndarray) -> float:
        return (trajectory_cost(shot, ch, xt, first, q_accel, q_dipole, src_of(ct), (z - ut[None], mask))
                + (float(np.sum((ut[cols] / sig[cols]) ** 2)) if cols.size else 0.0)
                + (float(np.sum((ct / SHAPE_PRIOR) ** 2)) if estimating else 0.0)
                + (float(np.sum(rest_sq - 2.0 * ut * rest_sum + rest_n * ut ** 2)) if held else 0.0))

    cost = total(x, u, cs)
    if cols.size or ns:
        f, q = transitions(shot.time[first:], q_accel, q_dipole)
        me = float(cfg.model.model_error)

    def gauss_newton(x: np.ndarray, u: np.ndarray, ct: np.ndarray, with_shape: bool) -> tuple:
        """One pass about ``x``: the smoother, then the shot-level unknowns
        (the offsets of ``cols``, and the shape with ``with_shape``)
        eliminated by their response; the proposal ``(x, p, u, c, u_std,
        shape covariance, run)``, its covariance ``p`` a function (made only
        for the accepted pass: no step reads it)."""
        s = state_scale(x[first + int(np.argmax(np.linalg.norm(x[first:, 6:9], axis=1)))])
        p0 = DIFFUSE * np.diag(s ** 2)
        zu = z - u[None]
        src = src_of(ct)
        again = run_filter(shot, q_accel, q_dipole, (first, x[first].copy(), p0), ch, **opts,
                           linearise_at=x, source=src, zmask=(zu, mask))
        pseudo = hold_at_rest(again, rest, s) if held else None
        gains = rts_gains(again, shot.time, q_accel, q_dipole)
        xn = rts_smooth(again, shot.time, q_accel, q_dipole, gains, covariance=False)[0]
        consider = None                  # the unknowns' part of the covariance (response, covariance)
        nu = cols.size
        npar = nu + (ns if with_shape else 0)
        un, cn, sd, ccov = u, ct, u_std, None
        if npar and np.all(np.isfinite(xn[first:])):
            used = (mask & ~again.rejected)[first:]
            xl = x[first:]
            m = xl.shape[0]
            hx, hj, jpl = measurement_jacobians(shot, ch, xl, src)
            rinv = 1.0 / (1.0 + (me * hx) ** 2)
            w = np.where(used, np.sqrt(rinv), 0.0)
            # the unknowns' Jacobian columns dh/dtheta: an offset raises its own coil's voltage by
            # one deviation; a shape coefficient adds its multipole term (physics.source_kernel)
            mp = shape.as_multipole(shape_vector(ct)) if with_shape else None

            def columns(jp: np.ndarray) -> np.ndarray:
                jc = np.zeros((m, nc, npar))
                jc[:, cols, np.arange(nu)] = 1.0
                if with_shape:
                    jc[:, :, nu:] = jp[:, :, SHAPE_ORDERS - 2] * SHAPE_SCALE
                return jc

            if with_shape and not estimating:           # the test's step: the passes' source is the dipole
                jpl = measurement_jacobians(shot, ch, xl, mp)[2]
            # the response S = dX/dtheta: one linear pass with the pass's own gains (the smoother
            # is linear in the measurements about this linearisation)
            if pseudo is None:
                resp = parameter_response(again, shot.time, q_accel, q_dipole, hj, np.where(used, rinv, 0.0),
                                          columns(jpl), gains)
            else:
                # the rest model's pseudo-measurement is one more update of the linear pass
                resp = parameter_response(again, shot.time, q_accel, q_dipole,
                                          *with_pseudo_rows(hj, np.where(used, rinv, 0.0), columns(jpl),
                                                            rest - first, pseudo), gains)
            if offset_prior is not None:     # the causal start's: dX/du at the window's end (Tracker._consider)
                again.info["offset_response_end"] = resp[-1, :, :nu].copy()
            lq = _scaled_cholesky(shot.time[first:], q, s)
            p0r = _process_whitened(xn[first:], f, lq, s).ravel()
            pm = np.stack([_process_whitened(resp[:, :, j], f, lq, s).ravel() for j in range(npar)], axis=1)
            if estimating:
                # the multipole's passes: H S_j + dh/dtheta_j by the Jacobians at the new trajectory
                # (one evaluation; the offsets' secant below costs one per coil, and the multipole over
                # disc coils takes ~2.5 ms a state)
                h0, hn, jpn = measurement_jacobians(shot, ch, xn[first:], src)
                b = (w[..., None] * (np.einsum("ncj,njp->ncp", hn, resp) + columns(jpn))).reshape(-1, npar)
            else:
                # H S_j by the secant of the model voltages from the new trajectory along the whole
                # response (for the offsets: measured against the central difference about x, the
                # linearisation the pass solved: straight_yaw far 0.1 %, seed 0, 0.208 mm at coverage
                # 0.87 against 0.219 at 0.81; on complex_manoeuvre late both 0.221 once the record's
                # tail is cut, which was what inflated the offsets' information there)
                h0 = _whitened_voltages(shot, ch, xn[first:], src)
                b = np.empty((h0.size, npar))
                jpn = measurement_jacobians(shot, ch, xn[first:], mp)[2] if with_shape else None
                for j in range(npar):
                    if j < nu:
                        hm = _whitened_voltages(shot, ch, xn[first:] + resp[:, :, j], src) - h0
                        hm[:, cols[j]] += 1.0
                    else:
                        # linear in the coefficient: the secant along a small step of its response,
                        # plus its own term
                        xs = xn[first:] + SHAPE_STEP * resp[:, :, j]
                        hm = ((_whitened_voltages(shot, ch, xs, src) - h0) / SHAPE_STEP
                              + jpn[:, :, SHAPE_ORDERS[j - nu] - 2] * SHAPE_SCALE[j - nu])
                    b[:, j] = (w * hm).ravel()
            r0 = (w * (zu[first:] - h0)).ravel()
            theta = np.r_[u[cols], ct if with_shape else np.zeros(0)]
            prior = np.r_[sig[cols] if nu else np.zeros(0), np.full(npar - nu, SHAPE_PRIOR)]
            info = b.T @ b + pm.T @ pm + np.diag(1.0 / prior ** 2)
            grad = b.T @ r0 - pm.T @ p0r - theta / prior ** 2
            if held and nu:
                # the samples at rest: z_c = u_c + noise on every coil (a held magnet induces nothing)
                info[np.arange(nu), np.arange(nu)] += rest_n[cols]
                grad[:nu] += rest_sum[cols] - rest_n[cols] * u[cols]
            try:
                cov = np.linalg.inv(info)
                d = cov @ grad
            except np.linalg.LinAlgError:
                cov = None
            if cov is not None and np.all(np.isfinite(d)):
                un = u.copy()
                un[cols] += d[:nu]
                sd = np.full(nc, np.nan)
                sd[cols] = np.sqrt(np.diag(cov))[:nu]
                if with_shape:
                    cn, ccov = ct + d[nu:], cov[nu:, nu:]
                xn = xn.copy()
                xn[first:] += np.einsum("nij,j->ni", resp, d)
                consider = (resp, cov)

        def pn() -> np.ndarray:
            out = rts_covariance(again, gains)
            if consider is not None:
                out[first:] += np.einsum("nic,cd,njd->nij", consider[0], consider[1], consider[0])
            return out

        again.consider = consider       # the joint posterior's low-rank part (mechanics.rts_chain)

        return xn, pn, un, cn, sd, ccov, again

    done, moved, floored = 0, False, bool(cols.size) and ch.noise_floored
    target, pending, tested, shape_taken = int(passes), None, False, False
    costs = [cost]                        # before the passes, then after each accepted one (converge)
    stalled = False                       # the last pass tried did not lower the cost
    far = False                           # the configured passes ended far from their fixed point (converge)
    dipole: tuple | None = None           # the dipole's solution while the multipole is tried
    while True:
        if pending is None:
            if not (done < target or (moved and done < target + EXTRA_PASSES)):
                if not (shape_test and not tested):
                    break
                # does the shot need more than a dipole? the score test of the multipole at the
                # dipole's solution: one Gauss-Newton step of the shape with its covariance
                tested = True
                prop = gauss_newton(x, u, cs, True)
                choice, test_info = _shape_score(prop[3], prop[5])
                if choice != "multipole":
                    break
                estimating = True
                cost = total(x, u, cs)
                dipole = (x, p, run, cost, u, u_std, done)    # kept unless the multipole earns its place
                dipole_costs = list(costs)
                pending, target, moved, far = prop, done + int(passes), False, False
                continue
            prop = gauss_newton(x, u, cs, estimating)
        else:
            prop, pending = pending, None
        done += 1
        xn, pn, un, cn, sd, ccov, again = prop
        step, accepted = 1.0, False
        for _ in range(4):
            xt = x.copy()
            xt[first:] = x[first:] + step * (xn[first:] - x[first:])
            ut = u + step * (un - u)
            ct = cs + step * (cn - cs)
            c = total(xt, ut, ct)
            if np.isfinite(c) and c <= cost:
                accepted = True
                break
            step *= 0.5
        stalled = not accepted
        if not accepted:
            if estimating and shape_test and not shape_taken:
                # the test chose the multipole, but its first pass did not lower the cost: the
                # dipole's solution stays, and the track says so
                estimating = False
                test_info["auto_source_model"] += "; its first pass did not lower the cost: the dipole's solution kept"
                break
            if shape_test and not tested:
                # no further pass of the dipole lowers the cost: on to the test
                target, moved = done, False
                continue
            break
        shape_taken = shape_taken or estimating
        # the offsets (on a noise-free record) or the shape still moving by half a posterior
        # deviation: not converged, pass again
        moved = floored and bool(np.nanmax(np.abs(ut - u)[cols] / sd[cols]) > 0.5)
        if estimating and ccov is not None:
            moved = moved or bool(np.max(np.abs(ct - cs) / np.sqrt(np.diag(ccov))) > 0.5)
            cs_cov = ccov
        # the configured passes' last lowered the cost by a large part of it (far_from_fixed_point):
        # they ended far from their fixed point, pass on while a pass lowers it by more than
        # CONVERGED_DROP; where not, they stop at the configured count (the 0.1 % rows' creep)
        if converge and done == target:
            far = converge == "always" or far_from_fixed_point(cost, c)
        moved = moved or (far and cost - c > CONVERGED_DROP)
        costs.append(c)
        x, p, run, cost, u, u_std, cs = xt, pn, again, c, ut, sd, ct
    if shape_taken and dipole is not None:
        drop = dipole[3] - cost
        test_info["auto_source_cost_drop"] = drop
        lead = float(cs[0] / np.sqrt(cs_cov[0, 0])) if cs_cov[0, 0] > 0 else 0.0
        floor = c3_floor_z(float(cs[0] * SHAPE_SCALE[0]), float(np.sqrt(max(cs_cov[0, 0], 0.0)) * SHAPE_SCALE[0]))
        keep, log_bf, occam, limit = multipole_earns_place(drop, cs_cov, SHAPE_PRIOR, lead, floor_z=floor)
        test_info.update(auto_source_log_bayes_factor=log_bf, auto_source_occam=occam,
                         auto_source_drop_limit=limit, auto_source_c3_z=lead, auto_source_c3_floor_z=floor)
        if not keep:
            # the score test is a linearisation at the dipole's solution and, on a short or
            # noisy record, not chi^2 under the dipole (its process-noise prior leaves a part of
            # the motion in the residuals, which the shape coefficients absorb: 1 % far seed 16,
            # score 22.7, cost drop 18.0, the multipole's track 23.4 mm at coverage 0 against the
            # dipole's 7.3 mm at 1.00); the passes measure what the multipole gives, and it must
            # earn its place by the Bayes factor (multipole_earns_place), so the dipole's
            # solution stays, and the track says so
            shape_taken = False
            test_info["auto_source_model"] = dipole_kept(
                test_info["auto_source_score"], test_info["auto_source_threshold"],
                "at its passes' solution " + shortfall(drop, limit, occam, lead, floor))
            x, p, run, cost, u, u_std, done = dipole
            costs, stalled = dipole_costs, True
    tail_info: dict = {}
    if tested_tail and run is not None and tail == "test":
        contradicts, stat, limit = tail_contradicts(u[cols], u_std[cols], sig[cols])
        said = f"chi2 {stat:.4g} {'>' if contradicts else '<='} {limit:.4g} over {cols.size} coils"
        if contradicts:
            # the weak far field after the signal, which the point dipole's chain predicts least
            # well, pulled the offsets from the pre-trigger's: complex_manoeuvre far 0.1 %, offsets
            # measured to 0.05 noise deviations moved by up to 0.41, rts 0.325 / 0.372 / 0.373 mm at
            # coverage 0.80 / 0.59 / 0.55 on seeds 0-2; with the tail cut 0.180 / 0.222 / 0.122 at
            # 1.00 / 0.96 / 1.00.  Cut wherever a pre-trigger measured them, it cost afrl_projectile
            # with its size unknown, 25 kHz, 0.301 -> 0.316 mm and complex_manoeuvre far 1 % seed 0
            # 0.944 -> 1.061 (hard_records_notes.md sessions 11-12)
            xc, pc, again = trajectory_smooth(shot, ch, x_in, first, q_accel, q_dipole, cfg, source, passes, p_in,
                                              offsets, shape, shape_test, offset_prior, rest=rest,
                                              tail="cut", rest_model=rest_model, converge=converge,
                                              passes_said=passes_said)
            if again is not None:
                cut = again.info.pop("smoother_tail_samples_cut", 0)
                again.info.update(smoother_tail_chi2=stat, auto_smoother_tail=(
                    f"left out ({cut} samples after the last one over {TAIL_SEEN:g} deviations): with it the "
                    f"offsets contradicted the pre-trigger's ({said})"))
                return xc, pc, again
            # the inner call returns no run only where it kept no pass (passes stopped at their cap
            # keep the last one: passes_converged): none lowered the cost, or only the multipole's,
            # which did not earn its place
            tail_info["auto_smoother_tail"] = (f"kept: the offsets contradicted the pre-trigger's ({said}), but "
                                               "without the tail no pass was kept (none lowered the cost, or only "
                                               "the multipole's, which did not earn its place)")
        else:
            tail_info["auto_smoother_tail"] = f"kept (the offsets it gives agree with the pre-trigger's: {said})"
        tail_info["smoother_tail_chi2"] = stat
    if tail == "cut":
        tail_info["smoother_tail_samples_cut"] = tail_cut
    if converge:
        why_passes = passes_converged(costs, stalled, None if converge == "always" else target)[1]
        if passes_said is not None:
            passes_said["auto_smoother_passes"] = why_passes
        tail_info["auto_smoother_passes"] = why_passes
    if callable(p):
        p = p()                          # the accepted pass's covariance
    if run is not None:
        run.info.update(tail_info)
        if signal_end is not None:
            run.info["smoother_signal_end"] = signal_end
            run.info["smoother_signal_cut"] = cut_said
    if run is not None and offsets:
        run.info.update({
            "auto_smoother_offsets": (f"variables of the smoother ({cols.size} coils, prior: {why}; {done} passes)"
                                      if cols.size else why if sig is None
                                      else "none (no coil with usable samples)"),
            "smoother_offset_V": np.where(np.isin(np.arange(nc), cols), u * ch.noise, np.nan),
            "smoother_offset_std_V": u_std * ch.noise})
    if run is not None and shape is not None:
        run.info.update(test_info)
        if shape_taken:
            run.info["source_model"] = "multipole"
            run.info["smoother_shape_passes"] = done
            c_est, c_std = shape_vector(cs)[SHAPE_ORDERS - 2], np.sqrt(np.diag(cs_cov)) * SHAPE_SCALE
            for i, order in enumerate(SHAPE_ORDERS):
                run.info[f"shape_c{order}"], run.info[f"shape_c{order}_std"] = float(c_est[i]), float(c_std[i])
    return x, p, run


TAIL_PROBABILITY = 0.999
"""Quantile of chi-square (one degree of freedom a coil) over which the
offsets the smoother's passes give with the record's tail contradict the
pre-trigger's (:func:`tail_contradicts`)."""


def after_signal(x: np.ndarray, p: np.ndarray, x_rts: np.ndarray, p_rts: np.ndarray, end: int | None,
                 rest: int | None = None) -> tuple[np.ndarray, np.ndarray, str]:
    """rts's track after the last sample where some channel sees the
    projectile strongly: where the Gauss-Newton passes left those samples
    out (:attr:`Channels.cut_after_signal <magfilter.preprocess.Channels.cut_after_signal>`:
    offsets no pre-trigger measured), their trajectory there is the motion
    model's prediction from sample ``end - 1`` alone, which does not follow a
    deceleration after it (sand_target late 1 %: the last strong sample is
    inside the array, and the prediction was off by 39 mm at its end and
    1.3 m at the record's, at coverage 0.66).  The first RTS pass (``x_rts``,
    ``p_rts``) took those samples with the first pass's offsets, whose error
    its measurement noise carries: from ``end`` on (up to ``rest``, where
    the rest model holds the state) the track is that pass's.

    Parameters
    ----------
    x, p : (N, 12), (N, 12, 12) arrays
        The passes' track.
    x_rts, p_rts : (N, 12), (N, 12, 12) arrays
        The first RTS pass's track (finite where ``x`` is).
    end : int or None
        The first sample the passes left out after the signal (their
        ``smoother_signal_end``); None where they kept the tail.
    rest : int, optional
        The rest cut's sample.

    Returns
    -------
    x, p : arrays
        The track, copies where changed.
    said : str
        The ``auto_smoother_after_signal`` text.
    """
    if end is None:
        return x, p, "the passes' (no cut after the signal)"
    stop = x.shape[0] if rest is None else max(int(rest), end)
    x, p = x.copy(), p.copy()
    x[end:stop], p[end:stop] = x_rts[end:stop], p_rts[end:stop]
    return x, p, (f"the first RTS pass's from sample {end} to {stop} (the passes left out the samples after the "
                  "signal, [ukf] signal_cut: their track there is the motion model's prediction)")


def tail_contradicts(shift: np.ndarray, post_std: np.ndarray, prior_std: np.ndarray) -> tuple[bool, float, float]:
    """Whether the offsets' corrections the smoother estimated (``shift``,
    noise deviations, about the pre-trigger's measurement, whose std is
    ``prior_std``) contradict that measurement.

    Where both are right, each correction is the difference of two
    estimates of one offset, the posterior's (std ``post_std``) nested in
    the prior's, so its variance is ``prior_std**2 - post_std**2``; the sum
    of the squared standardised corrections is chi-square with one degree
    of freedom a coil (those whose posterior is narrower than the prior).

    Returns
    -------
    contradicts : bool
        The sum over the :data:`TAIL_PROBABILITY` quantile.
    stat, limit : float
        The sum and the quantile.
    """
    var = prior_std ** 2 - post_std ** 2
    use = np.isfinite(shift) & np.isfinite(var) & (var > 0)
    if not use.any():
        return False, 0.0, float("inf")
    stat = float(np.sum(shift[use] ** 2 / var[use]))
    limit = float(chi2.ppf(TAIL_PROBABILITY, int(use.sum())))
    return stat > limit, stat, limit


SHAPE_STEP = 1e-3
"""Step (scaled shape units, :data:`magfilter.physics.SHAPE_SCALE`) of the
secant along a shape coefficient's response in :func:`trajectory_smooth`:
small, so the column is the Gauss-Newton tangent at the new trajectory."""

SHAPE_LEAD_DEVIATIONS = 5.0
"""How many posterior deviations from 0 the multipole's leading shape
coefficient ``c_3`` must be (:func:`multipole_earns_place`).  Not a
chi-square quantile: on point-dipole process-model shots the tests'
statistics are not chi-square (1 % far, 200 shots, rts: 5 of 122 over
the 0.999 quantile, seed 16's motion 12 of 40 noise draws), and there
the multipole's c_3 reached 3.8 and 4.6 deviations (seeds 68 and 127;
seed 68's multipole 2.80x the bound at coverage 0, the dipole's 1.57x at
1.00); the finite AFRL bodies at 1 % have 8.3-9.6 (the nosed body, rts,
seeds 3, 5, 7) to 17-25 (the uniform 200 and 150 mm bodies)."""

SHAPE_BAYES_FACTOR = 1000.0
"""The Bayes factor the multipole must reach against the dipole once its
passes have run (:func:`multipole_earns_place`; "decisive" on Jeffreys'
scale).  Under the dipole the exact Bayes factor, averaged over the
prior, reaches ``K`` with probability at most ``1/K``; its Laplace
approximation on one motion need not (1 % far seed 16: the graph's
``2 ln B`` is 28.6 on a point dipole), hence the c_3 requirement
(:data:`SHAPE_LEAD_DEVIATIONS`)."""


def multipole_earns_place(drop: float, shape_cov: np.ndarray, prior_std: float, lead_z: float,
                          factor: float = SHAPE_BAYES_FACTOR,
                          floor_z: float = np.inf) -> tuple[bool, float, float, float]:
    """Whether the multipole replaces the dipole once its passes have run:
    its Bayes factor against the dipole (Laplace approximation at the two
    solutions) exceeds ``factor``, its leading shape coefficient ``c_3`` is
    determined, and ``c_3`` is one a projectile can have.

    ``2 ln B = drop - ln det(P0 S^-1)``: the cost drop (-2 log posterior,
    the dipole's minus the multipole's) less the shape coefficients' Occam
    term, the log ratio of their prior covariance ``P0 = prior_std^2 I`` to
    their posterior ``S`` (the trajectory's own term, the same model on both
    sides, is left out).  A fixed chi-square threshold on the drop ignores
    how little the data determine the shape: on a short 1 % record two of
    the three coefficients are barely narrower than their prior.

    ``c_3`` (the body's axial spread, ``L^2/4 - 3 D^2/16`` for a uniform
    cylinder) is the multipole's leading term: a finite body shows itself
    there first (the AFRL bodies at 1 %: 8-25 deviations; c_4 and c_5 0-3),
    and a body whose c_3 vanishes (``L ~ 0.87 D``) is squat, with higher
    terms smaller still.  On the process-model shots where the score test
    misjudges a point dipole the drop comes from c_4 (a fore-aft
    asymmetry) with c_3 undetermined, the shape absorbing a part of the
    motion that the process-noise prior leaves in the residuals; so ``c_3``
    must differ from 0 by more than :data:`SHAPE_LEAD_DEVIATIONS`.

    Nor may ``c_3`` lie more than :data:`SHAPE_LEAD_DEVIATIONS` below
    :func:`magfilter.physics.c3_floor`, the least ``c_3`` of a body that fits
    through the gun's bore: a shape no projectile can have is no evidence
    for a body, but for a misfit of the dipole's solution that the shape
    coefficients absorb (eight-sensor sand_stop, a point dipole, at 1 %:
    seed 0's multipole at the configured q_dipole has ``c_3 = -7.3e-3
    m^2``, ``-3 D^2/8`` of a body 140 mm wide, 9.7 deviations from 0 with
    a cost drop of 182, gained in the samples after the projectile came to
    rest; its track's c2 error was 42.6 % RMS over seeds 0-4, the dipole's
    5.0 %).

    Parameters
    ----------
    drop : float
        Cost of the dipole's solution minus the multipole's.
    shape_cov : (k, k) array
        Posterior covariance of the scaled shape coefficients.
    prior_std : float
        Their prior std (the same units).
    lead_z : float
        ``c_3`` over its posterior std.
    factor : float
        The Bayes factor to reach.
    floor_z : float
        ``c_3`` less :func:`magfilter.physics.c3_floor`, over its posterior
        std (default: no floor).

    Returns
    -------
    keep : bool
    log_bf : float
        ``2 ln B``.
    occam : float
        ``ln det(P0 S^-1)``.
    limit : float
        The drop the multipole needed: ``occam + 2 ln factor``.
    """
    cov = np.asarray(shape_cov, float)
    sign, logdet = np.linalg.slogdet(cov) if np.all(np.isfinite(cov)) else (0.0, np.nan)
    if not sign > 0:
        return False, float("nan"), float("nan"), float("nan")
    occam = float(cov.shape[0] * np.log(prior_std ** 2) - logdet)
    limit = occam + 2.0 * float(np.log(factor))
    log_bf = float(drop) - occam
    return (bool(drop > limit and abs(float(lead_z)) > SHAPE_LEAD_DEVIATIONS
                 and not float(floor_z) < -SHAPE_LEAD_DEVIATIONS), log_bf, occam, limit)


def c3_floor_z(c3: float, c3_std: float) -> float:
    """``c_3`` (m^2) less :func:`magfilter.physics.c3_floor`, over its std
    (``floor_z`` of :func:`multipole_earns_place`; +inf without a std)."""
    return float((c3 - c3_floor()) / c3_std) if c3_std > 0 else float("inf")


def below_floor(floor_z: float) -> str:
    """What the track says where ``c_3`` lies ``-floor_z`` deviations below
    :func:`magfilter.physics.c3_floor` (:func:`shortfall`'s clause)."""
    return (f"c3 is {-floor_z:.3g} deviations below {c3_floor():.3g} m^2, the least of a body that fits "
            "through the gun's bore (physics.c3_floor)")


def shortfall(drop: float, limit: float, occam: float, lead_z: float, floor_z: float = np.inf) -> str:
    """What the multipole missed where :func:`multipole_earns_place` refused
    it, for the track's ``auto_source_model`` (``limit`` and ``occam`` are
    NaN where the shape's covariance was not finite and positive definite)."""
    out = []
    if float(floor_z) < -SHAPE_LEAD_DEVIATIONS:
        out.append(below_floor(floor_z))
    if not np.isfinite(limit):
        out.append(f"the Bayes factor could not be computed (the cost fell by {drop:.4g}, but the shape's "
                   "posterior covariance is not finite and positive definite)")
    elif not drop > limit:
        out.append(f"the cost fell by only {drop:.4g}, not more than {limit:.4g} (the shape's Occam term "
                   f"{occam:.4g} + 2 ln {SHAPE_BAYES_FACTOR:g})")
    if not abs(lead_z) > SHAPE_LEAD_DEVIATIONS:
        out.append(f"c3 is {lead_z:.3g} deviations from 0, not more than {SHAPE_LEAD_DEVIATIONS:g}")
    return " and ".join(out)


def dipole_kept(score: float, threshold: float, why: str) -> str:
    """The track's ``auto_source_model`` where the score test asked for the
    multipole (``score`` over ``threshold``) and ``why`` (what the multipole
    missed, e.g. :func:`shortfall`'s text) kept the dipole: rts's and the
    graph's."""
    return (f"dipole (the score test asked for the multipole ({score:.4g} > {threshold:.4g}), but {why}: "
            "the dipole's solution kept)")


SHAPE_TEST_PROBABILITY = 0.999
"""The source-model test's level (as the graph's): the multipole replaces
the dipole when the score statistic exceeds this quantile of chi^2 with one
degree of freedom per shape coefficient."""


def _shape_score(step: np.ndarray, cov: np.ndarray | None) -> tuple[str, dict]:
    """The score test of the multipole from one Gauss-Newton step ``step``
    of the scaled shape coefficients at the dipole's solution, and its
    covariance: ``step' cov^-1 step``, chi^2 with one degree of freedom per
    coefficient under the dipole; the choice and the track attrs."""
    if cov is None or not np.all(np.isfinite(cov)):
        return "dipole", {"auto_source_model": "dipole (the score test of the multipole could not be solved)"}
    stat = float(step @ np.linalg.solve(cov, step))
    limit = float(chi2.ppf(SHAPE_TEST_PROBABILITY, step.size))
    choice = "multipole" if stat > limit else "dipole"
    info = {"auto_source_model": f"{choice} (score test of the multipole's shape coefficients at the dipole's "
                                 f"solution: {stat:.4g} {'>' if stat > limit else '<='} {limit:.4g}, chi2_"
                                 f"{step.size} {SHAPE_TEST_PROBABILITY:g})",
            "auto_source_score": stat, "auto_source_threshold": limit}
    std = np.sqrt(np.diag(cov)) * SHAPE_SCALE
    for i, order in enumerate(SHAPE_ORDERS):
        info[f"auto_source_shape_c{order}"] = float(step[i] * SHAPE_SCALE[i])
        info[f"auto_source_shape_c{order}_std"] = float(std[i])
    return choice, info


REVERSE = np.r_[[1.0] * 3, [-1.0] * 3, [1.0] * 3, [-1.0] * 3]
"""Time reversal of the state: position and moment stay, their rates change sign."""


def extend_backward(shot: Shot, ch, x: np.ndarray, p: np.ndarray, k0: int, q_accel: float, q_dipole: float,
                    cfg: Config, source: Measurement | str | None = "auto", gains: bool = False,
                    down_to: int | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
    """Smoothed estimates before the filter's first sample, by a UKF run
    backward in time from the smoothed state at ``k0`` down to the trigger
    (or to ``down_to`` where given and earlier: :func:`passes_from`).

    Reversing time keeps position and moment, flips velocity and dipole rate,
    and flips the sign of every voltage (``V`` is linear in the rates); the
    same filter then runs on the reversed record, starting from the smoothed
    estimate at ``k0`` predicted one step back (so no sample is used twice).
    The estimate at ``k < k0`` is then conditioned on the samples from ``k`` to
    the end: all but the weak ones before ``k``, where the projectile is
    farther away.  ``source`` is the filter's measurement model
    (:func:`~.kalman.source_model`; ``"auto"``: chosen from ``cfg`` and the smoothed
    positions).

    ``gains``: also return the extension's chain (for
    :func:`magfilter.mechanics.rts_chain`'s ``backward``), so that the
    speeds' joint covariance, and with it the drag law, covers the samples
    before ``k0``.  The backward run's estimate at ``k`` is a filter's in
    reversed time, so its error is ``e_k = A_k e_{k+1}`` plus the noise of
    sample ``k`` and of the step, ``A_k = P_k (P^-_k)^-1 F`` (the backward
    run's posterior and prior at ``k``, ``F`` its transition from ``k+1``;
    ``I - K H`` times ``F``), and ``Cov(x_k, x_{k+1}) = A_k P_{k+1}``: the
    chain's gain ``J_k = A_k`` (time reversal's signs applied), with
    ``P_{k0}`` the smoothed covariance the run starts from.  Where ``P^-``
    and ``P`` are the linear filter's, ``P_k - J_k P_{k+1} J_k^T`` is
    positive semi-definite, so the joint is a covariance.

    Returns
    -------
    x, p : the smoothed arrays with samples ``trigger .. k0-1`` (``down_to ..``) filled in
    extended : (N,) bool array, the samples filled in
    info : dict, ``backward_samples`` and ``backward_gated``; with ``gains``
        also ``backward_gain``, a ``(k0 - trigger, 12, 12)`` array of
        ``J_k`` for ``k = trigger .. k0-1`` (``J_k`` links ``k`` to ``k+1``;
        an array, to be popped before the dict goes into a track's info)
    """
    import dataclasses

    from ..models import process_noise, transition

    n = shot.n_samples
    start = max(int(ch.trigger), 0) if down_to is None else max(min(int(down_to), int(ch.trigger)), 0)
    extended = np.zeros(n, bool)
    if k0 - start < 1:
        return x, p, extended, {"backward_samples": 0}
    if isinstance(source, str):
        source = source_model(shot, cfg, x[k0:, :3])[0]
    rev = slice(None, start - 1 if start > 0 else None, -1)        # samples n-1 .. start
    rshot = Shot(-shot.time[rev], -shot.voltage[rev], shot.coils, noise_std=shot.noise_std, source=shot.source)
    rch = dataclasses.replace(ch, offset=-ch.offset, saturated=ch.saturated[rev], spikes=ch.spikes[rev])
    kr = n - 1 - k0
    dt = float(shot.time[k0] - shot.time[k0 - 1])
    f = transition(dt)
    xr = REVERSE * x[k0]
    pr = REVERSE[:, None] * p[k0] * REVERSE[None]
    run = run_filter(rshot, q_accel, q_dipole, (kr + 1, f @ xr, f @ pr @ f.T + process_noise(dt, q_accel, q_dipole)),
                     rch, **filter_options(cfg), source=source)
    x, p = x.copy(), p.copy()
    idx = np.arange(kr + 1, rshot.n_samples)
    orig = n - 1 - idx
    x[orig] = REVERSE * run.x[idx]
    p[orig] = REVERSE[:, None] * run.p[idx] * REVERSE[None]
    extended[orig] = True
    info = {"backward_samples": int(idx.size), "backward_gated": int(run.rejected.sum())}
    if gains:
        info["backward_gain"] = backward_gains(run, rshot.time, kr + 1)
    return x, p, extended, info


def passes_from(ch, cfg: Config) -> tuple[int | None, str]:
    """Where rts's backward extension, and with it its Gauss-Newton passes,
    begin (``[ukf] smoother_from``): None, the trigger (``"trigger"``, the
    default); or the end of the quiet pre-trigger window (``"pretrigger"``,
    where one was found before the trigger), so that the samples between the
    window and the trigger, where the signal is below the trigger's threshold
    but above the noise on a weak record, enter the passes (the window's own
    samples are not: they measured the offsets the passes start from, and
    counted again they would count twice).  The track is published from the
    trigger on either way.  Those passes run to :data:`CONVERGED_DROP`
    (``converge="always"`` in :func:`trajectory_smooth`).  Measured on late 1 % process-model seed 9
    (bound_gap.md, session 18): rts 2.01x the smoothing bound -> 0.74x on
    its three draws, its offsets as unknowns of the passes then held by the
    samples before the trigger.

    Returns
    -------
    down_to : int or None
        The first sample of the extension (None: the trigger).
    said : str
        ``auto_smoother_from``: what was done.
    """
    if cfg.ukf.smoother_from != "pretrigger":
        return None, "the trigger ([ukf] smoother_from = trigger)"
    k = int(ch.n_pretrigger)
    if not ch.offsets_measured or k >= int(ch.trigger):
        return None, "the trigger (no quiet pre-trigger window before it)"
    return k, (f"sample {k}, the end of the quiet pre-trigger window: the {int(ch.trigger) - k} samples before the "
               f"trigger at {int(ch.trigger)} in the passes, the track published from the trigger on "
               "([ukf] smoother_from = pretrigger)")


def backward_gains(run: FilterRun, rtime: np.ndarray, s0: int) -> np.ndarray:
    """The chain's gains of a backward run's estimates
    (:func:`extend_backward`'s ``gains``), in the record's own time and
    signs.

    Parameters
    ----------
    run : FilterRun
        The filter run on the time-reversed record, its first update at
        reversed index ``s0`` (from a prior predicted from ``s0 - 1``: the
        smoothed state at the original ``k0``).
    rtime : (M,) array
        The reversed record's time axis (increasing).
    s0 : int
        The run's first processed reversed index.

    Returns
    -------
    (M - s0, 12, 12) array
        Row ``M - 1 - s`` is the gain of reversed index ``s`` (so the rows go
        in the record's own order, from its first filled sample to the one
        before ``k0``, whose gain links it to ``k0``): ``J = R A_s R`` with
        ``A_s = P_s (P^-_s)^-1 F_s`` (``F_s`` the run's step from ``s - 1``,
        the next sample in the record's order; ``R`` = :data:`REVERSE`).
    """
    m = rtime.shape[0]
    g = np.empty((m - s0, 12, 12))
    for s in range(s0, m):
        pp = run.p_prior[s]
        sc = np.sqrt(np.abs(np.diag(pp))) + 1e-300
        # (P^-)^-1 P, solved in the prior's own scale; A = ((P^-)^-1 P)^T F (both symmetric)
        w = np.linalg.solve(pp / np.outer(sc, sc), run.p[s] / sc[:, None]) / sc[:, None]
        a = w.T @ transition(float(rtime[s] - rtime[s - 1]))
        g[m - 1 - s] = REVERSE[:, None] * a * REVERSE[None]
    return g


def divergence_flags(run: FilterRun, window: int, prob: float = 0.999) -> np.ndarray:
    """Samples where the windowed NIS sum exceeds its chi-square bound (at
    probability ``prob``): innovations larger than the filter expects, a
    diverging filter.  (NIS below its bound means a conservative filter, for
    example a process noise larger than the shot needs; that is reported as
    ``mean_nis_per_channel``, not flagged.)

    Returns
    -------
    (N,) bool array
    """
    nis = np.nan_to_num(run.nis, nan=0.0)
    dof = run.n_used.astype(float)
    ok = run.processed & (dof > 0)
    flags = np.zeros(nis.size, bool)
    if ok.sum() < window:
        return flags
    cs_n = np.convolve(np.where(ok, nis, 0.0), np.ones(window), "same")
    cs_d = np.convolve(np.where(ok, dof, 0.0), np.ones(window), "same")
    hi = chi2.ppf(prob, np.maximum(cs_d, 1))
    full = np.convolve(ok.astype(float), np.ones(window), "same") >= window
    return full & (cs_n > hi)


def seen_samples(shot: Shot, ch) -> np.ndarray:
    """(N,) bool: the samples where some channel exceeds 20 noise deviations
    (the projectile is seen; the long flight far from the array says little
    about the motion inside it)."""
    return np.nan_to_num(np.nanmax(np.abs((shot.voltage - ch.offset) / ch.noise), axis=1)) > 20.0


def innovation_loglik(run: FilterRun, seen: np.ndarray, gate: float) -> float:
    """The filter's log-likelihood, a sum of ``log N(y; 0, S)`` over the
    ``seen`` samples, less ``gate^2 / 2`` per gated channel value (a
    rejected channel removes its term: the gate must not buy likelihood)."""
    return float(np.nansum(run.loglik[seen]) - 0.5 * gate ** 2 * float(run.rejected.sum()))


RTS_Q_DIPOLE_FLOOR = Q_DIPOLE_POINT_FLOOR
"""The lowest ``q_dipole`` (A^2 m^4/s^3) rts's walk tries where its track
stops inside the target: the graph's floor for a point dipole
(:data:`magfilter.estimators.graph.Q_DIPOLE_RANGE`, measured on
straight_yaw, graph_noise.md)."""

STOP_Q_DIPOLE_FLOOR = 1e2
"""The lowest ``q_dipole`` (A^2 m^4/s^3) of rts's plateau walk where its
track stops inside the target (``[ukf] stop_walk = "plateau"``,
:func:`stop_q_dipole`): over the 4 ms of a stop it lets the moment wander
~1.5e-3 A m^2 (1e8: ~1.5 A m^2 on a 2 A m^2 magnet).  On sand_stop 1 %
(eight sensors, seeds 10-14) the innovation likelihood rises 17-28 log units
from 1e8 to 1e6 and is flat (within 0.5) from 1e6 to 1e-2, while the law's
depth std falls 1.28 -> 0.87 mm from 1e8 to 1e2 and no further below
(benchmarks/results/mechanics.md, session 19)."""

STOP_Q_PLATEAU = 2.0
"""Log-likelihood margin of the plateau walk (:func:`stop_q_dipole`): it
goes on down while a value is within this of the best so far and takes
the smallest value within it of the best (about a 95 % likelihood-ratio
test of one parameter: the data cannot tell those values apart, and the
least wandering moment they accept is taken)."""


def stops_inside(shot: Shot, run: FilterRun, q_accel: float, q_dipole: float) -> bool:
    """Whether the RTS pass of ``run`` comes to rest between the target
    planes: its smoothed means cross the entry plane, not the exit plane,
    and have at least 8 samples inside after the entry (as
    :func:`magfilter.mechanics.drag_law`'s ``stopped_inside``, without its
    covariances and fit, which before session 12 were computed here and
    again by :func:`~.ukf.track`)."""
    from .. import mechanics as mech

    if shot.entry_x is None or shot.exit_x is None:
        return False
    xs = rts_smooth(run, shot.time, q_accel, q_dipole, covariance=False)[0]
    valid = run.processed & np.all(np.isfinite(xs), axis=1)
    ent = mech.crossings(xs[:, 0], valid, shot.entry_x)
    if ent.size == 0 or mech.crossings(xs[:, 0], valid, shot.exit_x).size:
        return False
    inside = valid & (xs[:, 0] > shot.entry_x) & (xs[:, 0] < shot.exit_x) & (np.arange(shot.n_samples) > ent[0])
    return int(inside.sum()) >= 8


REST_KEPT = 1e-3
"""Time (s) after a track comes to rest inside the target
(:func:`magfilter.mechanics.rest_start`) that rts's passes keep moving
freely; from there ``[ukf] smoother_rest = "hold"`` (the default since
session 13) holds the state at rest (velocity and moment rate 0,
:func:`hold_at_rest`) and takes the later samples as the offsets'
measurement (:func:`rest_offsets`), ``"cut"`` leaves them out.  The rule:
a magnet at rest induces nothing, so those samples can tell only the
offsets; left in a moving model, their fit biased the state.  Against the
cut (sand_stop 1 %, rts, seeds 0-19) the hold's depth error RMS is 1.34 ->
0.91 mm (eight sensors) and 2.08 -> 1.53 mm (ten), the ten-sensor depth
coverage 85 -> 100 % and c0's 90 -> 95 %; at 0.1 % (seeds 0-9) 0.12 -> 0.10
and 0.18 -> 0.15 mm; the graph likewise (benchmarks/results/mechanics.md,
session 13).  A magnet at rest
induces no voltage: those samples are noise, and their fit moved the state
the voltages do not see there (sand_stop at 1 %, eight sensors, seed 4:
the position 20 mm = 12 std past the stop, a coil's offset 13 std; ten
sensors, seed 0: the moment 0.45 A m^2 = 8.5 std high) and the drag law's
depth with it (7.2 std long; ten sensors -3.6 std).  Cut 1 ms after the
stop: +1.9 and -2.2 std; over seeds 0-19 at 1 % the depth's 95 % interval
covers the truth 100 % (eight) and 85 % (ten), c0's 95 % and 90 %
(benchmarks/results/mechanics.md, session 12).  Measured against 0.5 and
2 ms (session 15, rts, sand_stop 1 %, seeds 0-9, hold): c0, c2 and the
entry speed barely move (z RMS within 0.08), the law's depth error RMS is
1.14 / 1.17 / 1.30 mm (eight sensors) and 1.65 / 1.71 / 1.74 mm (ten) for
0.5 / 1 / 2 ms; the held track's own depth 1.35 / 1.40 / 1.90 and 1.68 /
2.63 / 3.56 mm, its std 1.22 / 1.34 / 1.58 and 1.97 / 2.34 / 3.13 mm:
shorter is better for the held position; not yet taken (10 seeds, the
graph not run at 0.5 ms)."""


def rest_cut(shot: Shot, x: np.ndarray, p: np.ndarray, valid: np.ndarray, what: str = "the passes",
             model: str = "cut") -> tuple[int | None, str]:
    """The first sample rts's passes (and the graph) leave out where the
    track comes to rest inside the target (:data:`REST_KEPT` after
    :func:`magfilter.mechanics.rest_start`), None where it does not; and the
    ``auto_smoother_rest`` text (``what`` names who leaves them out;
    ``model`` the ``[ukf] smoother_rest`` value: ``"hold"``, the rest model,
    holds the track at rest from there and takes those samples' voltages
    as the offsets' measurement, :func:`trajectory_smooth`)."""
    from .. import mechanics as mech

    k = mech.rest_start(x, p, valid, shot.entry_x, shot.exit_x)
    if k is None:
        return None, "all samples kept (the track does not come to rest inside the target)"
    cut = int(np.searchsorted(shot.time, shot.time[k] + REST_KEPT * (1.0 - 1e-9)))
    if cut >= shot.n_samples:
        return None, (f"all samples kept (at rest from {1e3 * shot.time[k]:.4g} ms, less than "
                      f"{1e3 * REST_KEPT:g} ms before the record ends)")
    if model == "hold":
        return cut, (f"held at rest from sample {cut} ({1e3 * shot.time[cut]:.4g} ms) in {what} (velocity and moment "
                     f"rate 0; those samples' voltages measure the offsets where they are unknowns, else "
                     f"are left out): the track is at rest from "
                     f"{1e3 * shot.time[k]:.4g} ms (sample {k}), {1e3 * REST_KEPT:g} ms moving freely; [ukf] "
                     f"smoother_rest = hold")
    return cut, (f"samples from {cut} ({1e3 * shot.time[cut]:.4g} ms) left out of {what}: the track is at rest "
                 f"from {1e3 * shot.time[k]:.4g} ms (sample {k}), {1e3 * REST_KEPT:g} ms kept; [ukf] smoother_rest "
                 f"= cut")


REST_PSEUDO_STD = 1e-4
"""Std of the rest model's zero-velocity and zero moment-rate
pseudo-measurement (:func:`hold_at_rest`), in units of the state's scale
(:func:`magfilter.models.state_scale`: at least 10 m/s, ``|m| 1000/s``)."""

AT_REST = np.r_[3:6, 9:12]
"""The state components a magnet at rest holds at zero: velocity and moment rate."""


def rest_offsets(z: np.ndarray, mask: np.ndarray, rest: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """What the samples at rest (from ``rest`` on) say about each coil's
    offset correction ``u_c`` (whitened units) under the rest model: a
    magnet at rest induces nothing, so ``z_kc = u_c + noise``.  Returns the
    count, sum and sum of squares of the usable whitened voltages per coil
    (C,) each: their cost is ``sum_k (z_kc - u_c)^2 = sq - 2 u sum + n u^2``."""
    use = mask[rest:]
    zr = np.where(use, z[rest:], 0.0)
    return use.sum(axis=0).astype(float), zr.sum(axis=0), (zr ** 2).sum(axis=0)


def held_start(x: np.ndarray, rest: int) -> np.ndarray:
    """A trajectory held at rest from sample ``rest`` on: the state there
    with zero velocity and moment rate (the rest model's start for
    :func:`trajectory_smooth`'s passes)."""
    out = x.copy()
    hold = x[rest].copy()
    hold[AT_REST] = 0.0
    out[rest:] = hold
    return out


def hold_at_rest(run: FilterRun, rest: int, scale: np.ndarray) -> np.ndarray:
    """The rest model in a filter run (in place): at sample ``rest`` the
    pseudo-measurement ``v = 0, dm/dt = 0`` (std :data:`REST_PSEUDO_STD`
    of ``scale``), and from there on the state held (each later prior and
    posterior the same), so that the RTS smoother ends on a projectile at
    rest; the samples at rest must be masked in the run (their voltages
    measure only the offsets: :func:`rest_offsets`).

    Returns
    -------
    (6, 12) array
        The pseudo-measurement's whitened Jacobian (per SI unit of the state),
        for :func:`with_pseudo_rows`.
    """
    k = int(rest)
    hs = np.zeros((AT_REST.size, 12))
    hs[np.arange(AT_REST.size), AT_REST] = 1.0 / REST_PSEUDO_STD      # scaled coordinates
    xs, ps = run.x[k] / scale, run.p[k] / np.outer(scale, scale)
    gain = np.linalg.solve(hs @ ps @ hs.T + np.eye(AT_REST.size), hs @ ps).T
    a = np.eye(12) - gain @ hs
    xn = (xs - gain @ (hs @ xs)) * scale
    pn = (a @ ps @ a.T + gain @ gain.T) * np.outer(scale, scale)
    pn = 0.5 * (pn + pn.T)
    run.x[k:], run.p[k:] = xn, pn
    run.x_prior[k + 1:], run.p_prior[k + 1:] = xn, pn
    return hs / scale[None, :]


def with_pseudo_rows(jac: np.ndarray, weight: np.ndarray, columns: np.ndarray, k: int, rows: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`parameter_response`'s ``jac``, ``weight`` and ``columns``
    with the rest model's pseudo-measurement (``rows``, (R, 12) whitened,
    from :func:`hold_at_rest`) as R more channels at sample ``k`` (of the
    response's samples), where no shot parameter enters."""
    m, c, _ = jac.shape
    r = rows.shape[0]
    ja = np.zeros((m, c + r, 12))
    ja[:, :c] = jac
    ja[k, c:] = rows
    wa = np.zeros((m, c + r))
    wa[:, :c] = weight
    wa[k, c:] = 1.0
    ca = np.zeros((m, c + r, columns.shape[2]))
    ca[:, :c] = columns
    return ja, wa, ca


def stop_q_dipole(shot: Shot, cfg: Config, ch=None, ch_info: dict | None = None,
                  first: tuple[float, float] | None = None, why: str = "the track stops inside the target",
                  plateau: bool = False) -> tuple[float, dict, tuple | None]:
    """``[ukf] q_dipole_select = "auto"`` where rts's track stops inside the
    target: ``q_dipole`` by the filter's innovation likelihood
    (:func:`innovation_loglik`), decades down from ``[model] q_dipole`` while
    it rises, not below :data:`RTS_Q_DIPOLE_FLOOR`.  Near rest the voltages
    fix only the product of moment and speed, and a loose moment trades its
    magnitude for the speed (benchmarks/results/mechanics.md, session 9).
    With ``plateau`` (``[ukf] stop_walk = "plateau"``): decades down while
    the value is within :data:`STOP_Q_PLATEAU` of the best so far, not below
    :data:`STOP_Q_DIPOLE_FLOOR`, and the smallest value within it of the
    best is taken: below 1e6 the likelihood is flat on a stop, and the
    moment's wander left at 1e8 widens the covariance of the distance
    travelled (the law's depth std 1.28 mm at 1e8, 0.87 mm at 1e2 on
    sand_stop 1 %, eight sensors; opt-in, as c0, c2 and the entry speed
    then under-cover: benchmarks/results/mechanics.md, session 19).

    Parameters
    ----------
    shot : Shot
    cfg : Config
    ch, ch_info
        As :func:`filter_shot`'s.
    first : (float, float), optional
        The configured value's log likelihood, already known (not run again).
    why : str
        Why the walk is made (the first words of ``auto_q_dipole``).
    plateau : bool
        The plateau walk (above) instead of the walk while it rises.

    Returns
    -------
    q_dipole : float
    info : dict
        ``auto_q_dipole`` (what was tried, log likelihood against the chosen),
        ``q_dipole_tried`` and ``q_dipole_log_likelihood`` (arrays).
    result : tuple or None
        :func:`filter_shot`'s return at the chosen value (None where that is
        ``first``'s, which this function did not run).
    """
    q = float(cfg.model.q_dipole)
    floor = STOP_Q_DIPOLE_FLOOR if plateau else RTS_Q_DIPOLE_FLOOR
    margin = STOP_Q_PLATEAU if plateau else 0.0
    tried: list[tuple[float, float]] = [first] if first is not None else []
    runs: dict[float, tuple] = {}
    if first is not None:
        q /= 10.0
    while q >= floor * (1.0 - 1e-9):
        got = filter_shot(shot, cfg.replace(model={"q_dipole": q}), False, ch, ch_info)
        tried.append((q, innovation_loglik(got[0], seen_samples(shot, got[3].with_offset_noise()),
                                           float(cfg.ukf.gate))))
        top = max(e for _, e in tried)
        if tried[-1][1] > max((e for _, e in tried[:-1]), default=-np.inf) or (plateau and tried[-1][1] >= top - margin):
            runs = {q: got}              # only the chosen run so far is kept (a run holds the whole record)
        if plateau:
            if not tried[-1][1] >= top - margin:
                break
        elif len(tried) > 1 and not tried[-1][1] > tried[-2][1]:
            break
        q /= 10.0
    best = max(tried, key=lambda t: t[1])
    chosen = min((t for t in tried if t[1] >= best[1] - margin), key=lambda t: t[0]) if plateau else best
    rows = ", ".join(f"{t:.2g}: {e - chosen[1]:+.1f}" for t, e in sorted(tried))
    rule = (f"the smallest within {margin:g} of the maximum innovation likelihood" if plateau
            else "maximum innovation likelihood")
    return chosen[0], {"auto_q_dipole": (f"{chosen[0]:.3g} A^2 m^4/s^3 ({why}: {rule}, decades down from the "
                                         f"configured {tried[0][0]:.3g}, not below {floor:.3g}; log likelihood "
                                         f"against the chosen: {rows}; q_dipole_select = {cfg.ukf.q_dipole_select}"
                                         + (f", stop_walk = {cfg.ukf.stop_walk})" if plateau else ")")),
                       "q_dipole_tried": np.array([t for t, _ in tried]),
                       "q_dipole_log_likelihood": np.array([e - chosen[1] for _, e in tried])}, runs.get(chosen[0])


def estimate_process_noise(shot: Shot, init: tuple, ch, cfg: Config, progress: bool = False,
                           source: Measurement | None = None) -> tuple[float, float, dict]:
    """Maximum innovation likelihood for ``(q_accel, q_dipole)``.

    A Nelder-Mead search over ``log10 q`` of the filter's log-likelihood
    (a sum of ``log N(y; 0, S)`` over the samples where some channel exceeds
    20 noise deviations), started from the configured values.  Each
    evaluation is one fast filter pass.
    """
    from scipy.optimize import minimize
    from tqdm import tqdm

    u = cfg.ukf
    opts = filter_options(cfg)
    bar = tqdm(desc="estimating q", unit="pass", disable=not progress, leave=False)

    # only samples where the projectile is seen: the long flight far from the
    # array says little about the motion inside it and would pull q down
    seen = seen_samples(shot, ch)

    def negll(lq: np.ndarray) -> float:
        bar.update(1)
        ll = innovation_loglik(run_filter(shot, 10 ** lq[0], 10 ** lq[1], init, ch, **opts, source=source),
                               seen, u.gate)
        return -ll if np.isfinite(ll) else 1e300

    x0 = np.log10([cfg.model.q_accel, cfg.model.q_dipole])
    res = minimize(negll, x0, method="Nelder-Mead",
                   options={"xatol": 0.05, "fatol": 0.5, "maxfev": 80, "initial_simplex":
                            np.array([x0, x0 + [1.0, 0.0], x0 + [0.0, 1.0]])})
    bar.close()
    qa, qd = 10 ** res.x
    return float(qa), float(qd), {"q_estimated": True, "q_passes": int(res.nfev)}


RECOVER_PROB = 1.0 - 1e-9
"""The chi-square probability a trailing NIS window must exceed for a re-seed
(far beyond :func:`divergence_flags`' 0.999: a re-seed costs a pointwise
seed, and a filter a little outside its bounds for a few samples, as at a
high sampling rate with biased offsets, is flagged but not lost)."""


def window_divergence(ok: np.ndarray, nis: np.ndarray, used: np.ndarray, window: int, prob: float) -> int | None:
    """The first sample whose trailing ``window`` samples (all of them
    ``ok``) have a NIS sum above its chi-square bound at ``prob`` (degrees
    of freedom: the channels ``used``); None if there is none.

    Parameters
    ----------
    ok : (N,) bool array
        The samples that count (processed, some channel used, NIS finite).
    nis, used : (N,) arrays
    window : int
    prob : float
    """
    if ok.sum() < window:
        return None
    cn, cd, cc = np.cumsum(np.where(ok, nis, 0.0)), np.cumsum(np.where(ok, used, 0.0)), np.cumsum(ok)
    k = np.arange(window, ok.size)
    bad = (cc[k] - cc[k - window] >= window) & (cn[k] - cn[k - window]
                                                > chi2.ppf(prob, np.maximum(cd[k] - cd[k - window], 1)))
    return int(k[np.argmax(bad)]) if bad.any() else None


def first_divergence(run: FilterRun, window: int, prob: float = 0.999) -> int | None:
    """The first sample whose trailing window of ``window`` processed samples
    has a NIS sum above its chi-square bound (at ``prob``): the causal form of
    :func:`divergence_flags`.  None if there is none."""
    ok = run.processed & (run.n_used > 0) & np.isfinite(run.nis)
    return window_divergence(ok, run.nis, run.n_used, window, prob)


def reseed(shot: Shot, ch, cfg: Config, start: int, source: Measurement | None = None
           ) -> tuple[int, np.ndarray, np.ndarray] | None:
    """A new seed at or after sample ``start``: with ``[seed] start =
    "batch"`` the batch start over a window sliding on from ``start``
    (:func:`scan_start`, the samples from ``start`` on only), else (or when
    it finds none) the pointwise seed of
    :func:`~magfilter.estimators.seed.initial_state` with its search
    starting there (the whole record's channels and flux); None if neither
    finds one."""
    import dataclasses

    from ..data import MagfilterError

    after = dataclasses.replace(ch, trigger=int(start))
    if cfg.seed.start == "batch":
        got = scan_start(shot, after, cfg, source)
        if got is not None:
            return got[0]
    try:
        k, x, p, _ = initial_state(shot, cfg, after)
    except MagfilterError:
        return None
    return k, x, p


OFFSET_START_STD = 1.0 / 3.0
"""The batch start with the offsets as unknowns (:class:`BatchStart`) is
accepted only below this fraction of ``[seed] start_position_std``: the
filter then takes its offsets as exact, and a start at 3 mm has offsets
off by 2-4 of their std (straight_yaw late with offsets, 0.1 %, seed 0)."""

START_OFFSETS_INFLATION = 3.0
"""The factor on the std of the offsets the batch start estimates (:class:`BatchStart`
with ``offsets``, where nothing measured them) that the :class:`~.ukf.Tracker`'s
filter carries (in its noise, and in the published covariances through
:meth:`~.ukf.Tracker._consider`).  The fit's Gauss-Newton covariance is right
locally (a half-deviation step of one offset raises the profile cost as
its curvature says, to 1 %) but not along the valley where the far
field's range, the moment's magnitude and the offsets trade: on
complex_manoeuvre late with offsets, 0.1 %, seeds 0-2, the accepted
start's offsets were 1.9-2.5 of their std off (rms over the 24 coils, up
to 5.7), the same over noise draws (5 draws on seed 0: bias 1-2.4 noise
deviations on the near coils, spread 0.1-0.2), and the fit with the true
offsets costs only 28 more (-2 log posterior) than the estimate, against
a Mahalanobis distance over 50; 1.1-1.4 on straight_yaw late (seeds 1,
2).  The filter took them as exact within that std: 1.95-2.62 mm at
coverage 0-0.37, and re-seeded after the array (hard_records_notes.md,
session 12).  Held out (seeds 3-5, 43d0691) the factor does not
generalise: complex_manoeuvre's ratio was 3.38 / 1.26 / 1.12 (x3: 1.13 /
0.42 / 0.37), its late offsets/all rows 3.19 / 2.82 mm at coverage 0.74 /
0.28 on seed 3 and 1.00 on seeds 4-5, and straight_yaw / sand_target
(ratio 0.60-1.36) at 1.00 on every held-out row.  Where the filter carries
the offsets as states (``[ukf] offset_states``; ``auto``'s choice for
``track``'s whole-record run on these records) the factor does not apply:
that filter starts from the fit's joint covariance
(:data:`OFFSET_STATES_INFLATION`) and corrects the offsets as the array's
samples arrive; it stays for the running Tracker (stream) and ``off``."""

FAR_FIELD_REFITS = 4
"""Refits of the causal start about the pre-trigger's offsets less the far
field predicted from the previous fit (:meth:`BatchStart._far_field_refit`)."""

FAR_FIELD_SHIFT = 1.0
"""A refit of the batch start about offsets less a far field under one
sample's noise (:meth:`BatchStart._far_field_refit`) is taken where it moves
the start's position by more than this squared Mahalanobis distance in the
first fit's covariance (one std)."""

CONSIDER_START_SAID = {
    "window": ("the offsets' consider term starts from the batch start's own error through the offsets it was fitted "
               "about as exact ([ukf] consider_start = window: a linear pass over its window)"),
    "zero": "the offsets' consider term starts from none at the batch start ([ukf] consider_start = zero)",
    "none": ("the offsets' consider term starts from none at the batch start (its window's sensitivity to them was "
             "not finite)"),
}
"""``auto_consider_start``'s words (:func:`consider_start`, a start fitted
about offsets with a std taken as exact, where the run publishes the
offsets' consider term)."""

FAR_REFIT_SAID = {
    "mean": ("the start is refitted about the pre-trigger's offsets less the far field its window held where that "
             "exceeds the window mean's own error, taken where it moves the start by more than its std (auto_init "
             "says if it was)"),
    "causal": ("the causal start is refitted about the pre-trigger's offsets less the far field its window held "
               "where that exceeds one sample's noise (auto_init says if it was)"),
    "whole": ("the whole-record start not refitted about the pre-trigger's offsets less the far field "
              "(\"mean\" would)"),
}
"""``auto_far_refit``'s words (:meth:`BatchStart.attempt`) for the ``[seed]
far_refit = "mean"`` rule, and for the default rule on the Tracker's (causal)
start and on the whole-record scan's."""


def quiet_offsets(ch) -> bool:
    """Whether ``ch``'s offsets in force are a quiet pre-trigger's mean, taken as exact (where no fit about
    them is consistent, the causal start may fit them from the record's first sample: ``[seed]
    start_offsets = "record"``, :meth:`BatchStart.attempt`).

    Parameters
    ----------
    ch : Channels
        The channels (:func:`magfilter.preprocess.analyse_channels`).

    Returns
    -------
    bool
        True where the offsets are the pre-trigger's mean, taken as exact.
    """
    return ch.offset_kind == "pretrigger" and bool(ch.offsets_exact)


START_PROB = 0.999
"""The batch start's fit is consistent when its cost (whitened residuals and
process-noise terms) stays below the chi-square bound at this probability."""


def _cv_fill(times: np.ndarray, x: np.ndarray, lo: int, hi: int) -> np.ndarray:
    """``x`` (N, 12) with its NaN rows in ``lo .. hi`` filled by the
    constant-velocity transition from the nearest finite row (backward before
    the finite stretch, forward after it)."""
    out = x.copy()
    fin = np.flatnonzero(np.all(np.isfinite(x[lo:hi + 1]), axis=1)) + lo
    a, b = int(fin[0]), int(fin[-1])
    for k in range(lo, a):
        out[k] = transition(float(times[k] - times[a])) @ x[a]
    for k in range(b + 1, hi + 1):
        out[k] = transition(float(times[k] - times[b])) @ x[b]
    return out


class BatchStart:
    """The causal start as soon as the data determine the state: a short
    batch Gauss-Newton solve of the trajectory over the samples so far
    (:meth:`attempt`), made again as samples arrive.

    Each attempt solves the window ``first .. end`` (from the channel
    analysis's trigger, or the sample a re-seed is sought from; at most
    ``[seed] start_window`` samples: a sliding window after that) by
    :func:`trajectory_smooth` on the record cut after ``end`` (``[seed]
    start_passes`` Gauss-Newton passes, each the linear filter and RTS
    smoother about the previous trajectory from a diffuse prior, with the
    process noise).  Multi-start: first from the last consistent attempt's
    trajectory carried on at constant velocity (the growing window); only
    when that solve is not consistent (or there is none), from the
    constant-velocity trajectories through straight lines of pointwise fits
    at the window's end (:class:`~magfilter.estimators.seed.LineGuesses`:
    :func:`~magfilter.estimators.seed.line_guess` over ``init_window`` and
    twice as many samples, its warm fits compiled, on one fit problem per
    attempt); the lowest cost wins.  The state at ``end`` is
    the filtered estimate there, its covariance the Gauss-Newton posterior
    scaled by the reduced chi-square of the fit (the cost over the strong
    samples' channels, less 12) where above one.  Accepted when that cost is
    below its chi-square bound at :data:`START_PROB`, the position std below
    ``[seed] start_position_std`` (3 mm; 1 cm starts earlier, with a
    seed coverage below 0.9: ``ukf_updates.md``) and the position inside
    the grown coil box.
    The filter starts at ``end + 1`` from the prediction there, so no sample
    is used twice.  Only samples up to ``end`` are read: the start is causal
    given the channel analysis ``ch`` it is handed (the Tracker's is of the
    samples so far; :func:`scan_start`'s, from :func:`filter_shot`, is the
    whole record's: its trigger, noise and offsets read every sample).

    With ``offsets`` (the :class:`~.ukf.Tracker`'s), on channels whose offsets
    neither a pre-trigger nor the data measured: an attempt whose fit with
    the offsets taken as zero is not consistent is solved again with every
    coil's offset an unknown of the fit (:func:`trajectory_smooth`'s, prior
    0 +- ``[ukf] offset_prior`` deviations), accepted only below
    :data:`OFFSET_START_STD` of the position std limit; the accepted
    start's info then holds ``init_offsets_V`` and ``init_offsets_std_V``
    (scaled as the covariance, and by :data:`START_OFFSETS_INFLATION`), which the Tracker's filter takes as its
    offsets (:func:`start_offsets`).  A fit consistent with zero offsets
    keeps them zero (straight_yaw late clean: the start and the track are
    unchanged).

    On a quiet pre-trigger's offsets, an accepted attempt is fitted again
    about the offsets less the projectile's far field the window held,
    predicted from it (:meth:`_far_field_refit`): by default (``[seed]
    far_refit = "sample"``) the Tracker's start only, where that far field
    exceeds one sample's noise; opt-in (``"mean"``) also the whole-record
    scan's, where it exceeds the window mean's own error, taken where it
    moves the start by more than its std, and the attempt refused where
    such a refit is not accepted.  The accepted start's info says which
    rule ran (``auto_far_refit``).

    Opt-in ``[seed] start_offsets = "record"`` (the Tracker's first start only,
    ``from_record``): where the fit about a quiet pre-trigger's offsets taken as
    exact is not consistent, the attempt is solved again over the window from
    the record's first sample (while it is at most ``start_window`` samples)
    with every coil's offset an unknown, accepted below ``start_position_std``
    itself, with no far-field refit after it (late 1 % process-model records:
    the pre-trigger's offsets 0.5-1.1 noise deviations off by the far field
    they held, every attempt inconsistent; bound_gap.md, session 19).

    Attempts are capped on records where no window is determined: after
    ``[seed] start_attempts`` consecutive attempts not accepted, the gap to
    the next attempt doubles with each further failure (from twice ``[seed]
    start_stride`` on), so a search over N samples makes about
    ``start_attempts + log2 N`` attempts; calls inside a gap return None at
    once (:attr:`skipped`).  The accepted start's info then says so
    (``auto_start_cap``, :meth:`cap_note`).

    Attributes
    ----------
    attempts : int
        Attempts made (calls skipped by the cap, or with too short a window, not counted).
    failed, skipped : int
        Consecutive attempts not accepted; calls skipped by the cap.
    capped_at : int or None
        The attempt sample at which the cap first acted.
    far_refused : int
        Accepted attempts refused because their refit about the pre-trigger's offsets less the far
        field was not accepted (:meth:`_far_field_refit`).
    solves : int
        Batch solves made (one to three an attempt).
    guesses : :class:`~magfilter.estimators.seed.LineGuesses`
        The line guesses, with their fit counts.
    trajectory : (x, lo, end) or None
        The last consistent solve (the next attempt's warm start).
    lead : (lo, x, p, gains) or None
        The accepted attempt's smoothed window trajectory and its RTS gains (:attr:`FilterRun.lead`).
    """

    def __init__(self, cfg: Config, source: Measurement | None = None, offsets: bool = False,
                 from_record: bool = False):
        from .seed import LineGuesses

        self.cfg = cfg
        self.source = source
        self.offsets = bool(offsets)
        self.from_record = bool(from_record)
        self.attempts = 0
        self.solves = 0
        self.failed = 0
        self.skipped = 0
        self.capped_at: int | None = None
        self.far_refused = 0
        self._tried: np.ndarray | None = None
        self._next: int | None = None
        self.guesses = LineGuesses()
        self.trajectory: tuple[np.ndarray, int, int] | None = None
        self.lead: tuple | None = None
        self._box: tuple[np.ndarray, np.ndarray] | None = None

    def attempt(self, shot: Shot, ch, end: int, first: int | None = None
                ) -> tuple[tuple[int, np.ndarray, np.ndarray], dict] | None:
        """One attempt at sample ``end`` (``first``: the window's first
        sample, default the trigger).

        Returns
        -------
        ((k0, x0, p0), info) or None
            ``k0 = end + 1`` and the prior there; info: ``init_sample``,
            ``init_source`` ("batch"), ``init_window_first``, ``init_chi2``
            (reduced chi-square), ``init_position_std_m``, and
            ``auto_start_cap`` if the attempt cap acted in this search, and
            ``init_offsets_sensitivity`` (not a track attr: the pass
            :func:`consider_start` makes) where the fit took offsets with a
            std as exact.  None when not accepted (or skipped by the cap).
        """
        from .fluxfit import grown_box

        sc = self.cfg.seed
        w = int(sc.init_window)
        lo = max(int(ch.trigger) if first is None else int(first), 0, end + 1 - int(sc.start_window))
        if end - lo + 1 < 2 * w or end + 1 >= shot.n_samples:
            return None
        if self._next is not None and end < self._next:
            self.skipped += 1
            return None
        self.attempts += 1
        if self._box is None:
            self._box = grown_box(shot)
        got = self._solve_at(shot, ch, end, lo)
        whole = False
        if got is None and self.offsets and not ch.offsets_measured and not ch.offsets_from_data:
            # the offsets taken as zero give no consistent fit: try them as unknowns of the fit
            got = self._solve_at(shot, ch, end, lo, offsets=True)
        elif got is None and self.from_record and self.cfg.seed.start_offsets == "record" and quiet_offsets(ch) \
                and end + 1 <= int(sc.start_window):
            # the quiet pre-trigger's offsets give no consistent fit (the far field its window held): the window
            # from the record's first sample, every coil's offset an unknown (the pre-trigger's samples measure them)
            got = self._solve_at(shot, ch, end, 0, offsets=True, whole=True)
            whole = got is not None
        mean = self.cfg.seed.far_refit == "mean"
        if (got is not None and not whole and self.cfg.health.offsets == "auto" and ch.offset_kind == "pretrigger"
                and ch.offsets_exact):
            if self.offsets or mean:
                got = self._far_field_refit(shot, ch, end, lo, got)
            if got is not None:
                rule = "mean" if mean else "causal" if self.offsets else "whole"
                got[1]["auto_far_refit"] = f'[seed] far_refit = "{self.cfg.seed.far_refit}": ' + FAR_REFIT_SAID[rule]
        cap = int(sc.start_attempts)
        if got is not None:
            if self.capped_at is not None:
                got[1]["auto_start_cap"] = self.cap_note()
            self.failed, self._next = 0, None
            return got
        self.failed += 1
        if cap > 0 and self.failed >= cap:
            self._next = end + int(sc.start_stride) * 2 ** (self.failed - cap + 1)
            if self.capped_at is None:
                self.capped_at = end
        return None

    def rebase(self, shift: int) -> None:
        """The records' sample ``shift`` becomes sample 0 (a :class:`~.ukf.Tracker`
        whose ring dropped ``shift`` samples during a re-seed's search): the
        warm start's trajectory and the cap's next attempt are moved with it
        (the warm start is dropped once its window has left)."""
        if self._next is not None:
            self._next -= shift
        if self.trajectory is not None:
            x, lo, end = self.trajectory
            self.trajectory = (x[shift:], lo - shift, end - shift) if lo >= shift else None

    def _far_field_refit(self, shot: Shot, ch, end: int, lo: int, got: tuple) -> tuple | None:
        """The accepted start ``got`` fitted again about the pre-trigger's
        offsets less the far field its window held as predicted from it
        (:func:`~magfilter.preprocess.far_field_offsets`), again while it
        moves by more than a tenth of a noise deviation (at most
        :data:`FAR_FIELD_REFITS` times).  The fit made about offsets biased
        by the far field is biased itself, and so is the far field predicted
        from it (tumbling late 0.1 %: corrected offsets off by 1.0-1.3 noise
        deviations rms from the first fit's start, 0.2 from the true start).

        ``[seed] far_refit = "sample"`` (the default): the Tracker's start
        only (``offsets``: its offsets are those of its samples so far),
        where that far field exceeds one sample's noise on some coil
        (:func:`~magfilter.preprocess.far_field_held`); the last consistent
        fit is returned.

        ``"mean"`` (opt-in): also below one sample's noise, on the
        whole-record scan's start as on the Tracker's, where the far field
        exceeds the window mean's own error ``noise / sqrt(n)``
        (``far_field_held(..., per_mean=True)``; the fit takes the offsets as
        exact).  There the refit is taken where it moves the start's
        position by more than its std (:data:`FAR_FIELD_SHIFT`); where the
        first refit is not accepted, the attempt is refused (counted in
        :attr:`far_refused`) if that refit's solution (consistent but not
        determined, or the lowest-cost inconsistent one) moved the start
        by more than its std, else the first fit is kept.  The fit's window
        has tens to hundreds of samples, so a far field under one sample's
        noise biases it still: tumbling late 1 %, 58-60 pre-trigger samples
        holding up to 0.5-0.75 noise deviations (4-6 of the mean's error),
        the whole-record start 10-17 mm off at a 3 mm std (position NEES
        15-57, seeds 1-3), refitted 1-2; the far starts' long pre-triggers
        (0.04-0.2 deviations, 1-3 of the mean's error) move their starts by
        0.07-0.6 of a std, and keep them.  Opt-in because fixedlag seed 5
        there loses (+15 % RMSE, coverage 0.96 -> 0.76;
        ``hard_records_notes.md``, session 18)."""
        from ..preprocess import FAR_FIELD_HELD, far_field_held, far_field_offsets

        mean = self.cfg.seed.far_refit == "mean"
        cff = far_field_offsets(shot, ch, got[0][0], got[0][1])
        held = self.offsets and far_field_held(cff) > FAR_FIELD_HELD
        if not held and (not mean or far_field_held(cff, per_mean=True) <= 1.0):
            return got
        first, kept = got, (self.trajectory, self.lead)

        def shift_of(x0: np.ndarray) -> float:
            """The squared Mahalanobis distance of ``x0``'s position from the first fit's, in its covariance."""
            d = x0[:3] - first[0][1][:3]
            return float(d @ np.linalg.solve(first[0][2][:3, :3], d))

        refits = 0
        for _ in range(FAR_FIELD_REFITS):
            again = self._solve_at(shot, cff, end, lo)
            if again is None:
                if not refits and not held:
                    # the refit not accepted: refuse the attempt only where it was going to move the start
                    tried = self._tried
                    if tried is not None and shift_of(tried) > FAR_FIELD_SHIFT:
                        self.far_refused += 1
                        return None
                    self.trajectory, self.lead = kept
                    return first
                break
            got, refits = again, refits + 1
            new = far_field_offsets(shot, ch, got[0][0], got[0][1])
            if new.far_field_V is None:          # no far field predicted from this fit: keep the last
                break
            moved = float(np.max(np.abs(new.far_field_V - cff.far_field_V) / ch.noise))
            cff = new
            if moved <= 0.1:
                break
        if not refits:
            return got
        if held:
            got[1]["auto_init"] += (f"; fitted {refits} time(s) more about the {int(ch.n_pretrigger)}-sample "
                                    f"pre-trigger's offsets less the far field its window held (up to "
                                    f"{far_field_held(cff):.3g} noise deviations), predicted from the fit before")
            return got
        shift = shift_of(got[0][1])
        if shift <= FAR_FIELD_SHIFT:
            self.trajectory, self.lead = kept
            return first
        got[1]["auto_init"] += (f"; fitted {refits} time(s) more about the {int(ch.n_pretrigger)}-sample "
                                f"pre-trigger's offsets less the far field its window held (up to "
                                f"{far_field_held(cff):.3g} noise deviations, "
                                f"{far_field_held(cff, per_mean=True):.3g} of its mean's error), predicted from "
                                f"the fit before (the start moved by {np.sqrt(shift):.3g} of its std)"
                                + (f"; {self.far_refused} earlier accepted attempt(s) refused: their refit moved "
                                   "the start but was not accepted" if self.far_refused else ""))
        return got

    def cap_note(self) -> str:
        """What the attempt cap did (``auto_start_cap`` in the track), or "" if it never acted."""
        if self.capped_at is None:
            return ""
        return (f"batch start: {int(self.cfg.seed.start_attempts)} attempts without a determined window by sample "
                f"{self.capped_at} ([seed] start_attempts), then the gap to each next attempt doubled; "
                f"{self.attempts} attempts made, {self.skipped} skipped")

    def _solve_at(self, shot: Shot, ch, end: int, lo: int, offsets: bool = False, whole: bool = False
                  ) -> tuple[tuple[int, np.ndarray, np.ndarray], dict] | None:
        """The attempt at ``end`` over the window from ``lo`` (:meth:`attempt`); ``whole``: the window
        from the record's first sample with the offsets unknowns about a quiet pre-trigger's (``[seed]
        start_offsets = "record"``), accepted below ``[seed] start_position_std`` itself."""
        import dataclasses

        from .fluxfit import flux_problem

        cfg, source = self.cfg, self.source
        sc = cfg.seed
        w = int(sc.init_window)
        m = end + 1
        ps = Shot(shot.time[:m], shot.voltage[:m], shot.coils, noise_std=shot.noise_std, source=shot.source)
        pch = dataclasses.replace(ch, saturated=ch.saturated[:m], spikes=ch.spikes[:m])
        qa, qd = float(cfg.model.q_accel), float(cfg.model.q_dipole)
        z, mask = whiten(ps, pch)
        nc = z.shape[1]
        # no pre-trigger measured the offsets (nor the data, before): unknowns of the solve
        est = offsets
        prior = np.full(nc, float(cfg.ukf.offset_prior)) if est else None
        # the lowest-cost solve's state at end, accepted or not: the far-field refit's shift, which only
        # the "mean" rule asks for (_far_field_refit), so formed only under it
        lowest: list | None = [np.inf, None] if sc.far_refit == "mean" else None
        self._tried = None

        def solve(xs: np.ndarray) -> tuple | None:
            """The batch solve from ``xs``: (cost, dof, x, p, offsets, their std) if consistent, else None."""
            self.solves += 1
            with np.errstate(all="ignore"):
                x, p, run = trajectory_smooth(ps, pch, xs, lo, qa, qd, cfg, source, int(sc.start_passes),
                                              offsets=est, offset_prior=prior)
                if run is None or not np.all(np.isfinite(x[lo:])):
                    return None
                off = np.zeros(nc)
                off_std = np.zeros(nc)
                resp = np.zeros((12, nc))
                ocov = np.zeros((nc, nc))
                if est:
                    got = np.isfinite(run.info["smoother_offset_V"])
                    off[got] = run.info["smoother_offset_V"][got]
                    off_std[got] = run.info["smoother_offset_std_V"][got]
                    if "offset_response_end" in run.info:
                        resp[:, got] = run.info["offset_response_end"]
                    # their joint covariance (whitened; the offsets as states of the filter take it)
                    ig = np.flatnonzero(got)
                    if run.consider is not None and run.consider[1].shape[0] >= ig.size:
                        ocov[np.ix_(ig, ig)] = run.consider[1][:ig.size, :ig.size]
                    else:
                        ocov[ig, ig] = (off_std[ig] / pch.noise[ig]) ** 2
                strong = np.zeros(m, bool)
                strong[lo:] = np.max(np.abs(_whitened_voltages(ps, pch, x[lo:], source)), axis=1) >= WEAK
                use = mask & strong[:, None]
                cost = trajectory_cost(ps, pch, x, lo, qa, qd, source, (z - off[None] / pch.noise, use))
            dof = int(use.sum()) - 12 - (int(np.sum(off_std > 0)) if est else 0)
            if lowest is not None and np.isfinite(cost) and cost < lowest[0]:
                lowest[:] = [cost, x[end].copy()]
            ok = dof >= 1 and np.isfinite(cost) and cost <= chi2.ppf(START_PROB, dof)
            return (cost, dof, x, p, off, off_std, resp, ocov, run, use) if ok else None

        best = None
        if self.trajectory is not None:
            xp, lp, ep = self.trajectory
            if lp <= end and ep >= lo:
                xs = np.full((m, 12), np.nan)
                a, b = max(lo, lp), min(end, ep)
                xs[a:b + 1] = xp[a:b + 1]
                best = solve(_cv_fill(ps.time, xs, lo, end))
        if best is None:
            # no consistent warm solve: the straight lines of pointwise fits
            pb = flux_problem(ps, pch)
            for g in self.guesses(ps, pb, end, w, sc):
                xs = np.full((m, 12), np.nan)
                xs[end] = g
                got = solve(_cv_fill(ps.time, xs, lo, end))
                if got is not None and (best is None or got[0] < best[0]):
                    best = got
        dt = float(shot.time[end + 1] - shot.time[end])
        if best is None:
            if lowest is not None and lowest[1] is not None:
                self._tried = transition(dt) @ lowest[1]
            return None
        cost, dof, x, p, off, off_std, resp, ocov, last, use = best
        if lowest is not None:
            self._tried = transition(dt) @ x[end]
        self.trajectory = (x, lo, end)
        red = cost / dof
        pe = p[end] * max(1.0, red)
        std = float(np.sqrt(np.max(np.diag(pe)[:3])))
        box = self._box
        limit = sc.start_position_std * (OFFSET_START_STD if est and not whole else 1.0)
        if not (std < limit and np.all(x[end, :3] >= box[0]) and np.all(x[end, :3] <= box[1])):
            return None
        self.lead = (lo, x[lo:m].copy(), p[lo:m] * max(1.0, red), window_gains(last, ps.time, qa, qd, lo))
        f = transition(dt)
        x0 = f @ x[end]
        p0 = f @ pe @ f.T + process_noise(dt, qa, qd)
        info = {"init_sample": m, "init_source": "batch", "init_window_first": lo, "init_chi2": float(red),
                "init_position_std_m": std,
                "auto_init": f"batch start at sample {m}: a Gauss-Newton trajectory fit of samples {lo}-{end} "
                             f"(chi2/dof {red:.3g}{', covariance scaled by it' if red > 1 else ''}, position std "
                             f"{std * 1e3:.3g} mm < [seed] start_position_std"
                             + (f"; the {int(np.sum(off_std > 0))} coils' DC offsets unknowns of the fit about "
                                f"the {int(ch.n_pretrigger)}-sample pre-trigger's, the window from the record's "
                                "first sample: with them exact no fit was consistent, [seed] start_offsets = "
                                "record)" if whole else
                                f"; the {int(np.sum(off_std > 0))} coils' DC offsets unknowns of the fit, no "
                                "pre-trigger measured them)" if est else ")")}
        if not est and pch.offset_std is not None:
            # the fit took the offsets in force as exact: its error through them, which a published
            # consider term starts from (kalman.consider_path; the start's covariance lacks it).  Handed on
            # as the pass to make (consider_start), made only by a run that publishes the term: not by rts's
            # or the graph's, nor for a far-field refit's solves that are not kept
            def window() -> np.ndarray | None:
                sens = window_offsets_sensitivity(ps, pch, x, lo, use, qa, qd, cfg, source)
                return None if sens is None else f @ sens

            info["init_offsets_sensitivity"] = window
        if est:
            # their std scaled as the state's covariance is
            # and the start's error through them (dx/du, whitened offsets), carried to the first sample
            # (widened by START_OFFSETS_INFLATION: the fit's covariance is right only locally)
            info.update({"init_offsets_V": off,
                         "init_offsets_std_V": START_OFFSETS_INFLATION * off_std * np.sqrt(max(1.0, red)),
                         "init_offsets_response": f @ resp,
                         "init_offsets_cov": ocov * max(1.0, red)})
        return (m, x0, 0.5 * (p0 + p0.T)), info


def consider_start(window: Callable[[], np.ndarray | None], cfg: Config) -> tuple[np.ndarray | None, str]:
    """Where a run publishes the offsets' consider term from a batch start
    fitted about offsets taken as exact (the start info's
    ``init_offsets_sensitivity``, ``window``: the pass that gives its
    sensitivity to them, :meth:`BatchStart._solve_at`): that sensitivity
    ((12, C), SI state per volt, at the start's sample; None under ``[ukf]
    consider_start = "zero"`` or where it is not finite) and the
    ``auto_consider_start`` words (:data:`CONSIDER_START_SAID`).  Only
    fixedlag, the whole-record ukf path and the :class:`~.ukf.Tracker`
    (with a consider term in force) call it: the pass is not made for a run
    whose covariances leave the term out (rts, the graph).

    Parameters
    ----------
    window : callable
        ``window()`` -> (12, C) array or None.
    cfg : Config
    """
    if cfg.ukf.consider_start == "zero":
        return None, CONSIDER_START_SAID["zero"]
    sens = window()
    return sens, CONSIDER_START_SAID["window" if sens is not None else "none"]


def window_offsets_sensitivity(shot: Shot, ch, x: np.ndarray, lo: int, used: np.ndarray, q_accel: float,
                               q_dipole: float, cfg: Config, source: Measurement | None) -> np.ndarray | None:
    """(12, C), SI state per volt: the sensitivity of a batch start's window
    solution ``x`` (samples ``lo ..``, the window's last sample the shot's)
    at its last sample to the offsets it was fitted about, taken as exact
    (:class:`BatchStart`, ``[ukf] consider_start = "window"``), or None.

    One more linear pass over the window about the solution itself (the
    Gauss-Newton pass of :func:`trajectory_smooth`: from its diffuse prior,
    every update linearised at ``x``, on the channels ``used`` (N, C)), and
    the Schmidt recursion over it with the same Jacobians
    (:func:`~.kalman.offsets_sensitivity`): about the fit's own
    linearisation the recursion and the pass agree (the fit's last pass was
    linearised about the trajectory before it, and with a diffuse prior a
    gain from one linearisation and a Jacobian from another do not cancel:
    complex_manoeuvre far 0.1 % s0, a position std 1e8 times the fit's).

    Parameters
    ----------
    shot : Shot
        The shot the window is taken from (its last sample the window's last).
    ch : Channels
        The channels in force (the offsets the fit took as exact).
    x : (N, 12) array
        The window solution (SI), finite from ``lo`` on.
    lo : int
        The window's first sample.
    used : (N, C) bool array
        The channels the fit used at each sample.
    q_accel, q_dipole : float
        The process noise of the fit.
    cfg : Config
        The configuration (the filter's options, ``[model] model_error``).
    source : Measurement or None
        The source model (None: the point dipole).

    Returns
    -------
    (12, C) array or None
        SI state per volt at the window's last sample; None where the pass is not finite.
    """
    from ..bounds import DIFFUSE

    xw = np.asarray(x, float)
    if not np.all(np.isfinite(xw[lo:])):
        return None
    sc = state_scale(xw[lo + int(np.argmax(np.linalg.norm(xw[lo:, 6:9], axis=1)))])
    z, _ = whiten(shot, ch)
    opts = dict(filter_options(cfg), update="iekf", iterations=1, gate=np.inf)
    with np.errstate(all="ignore"):
        run = run_filter(shot, q_accel, q_dipole, (lo, xw[lo].copy(), DIFFUSE * np.diag(sc ** 2)), ch, **opts,
                         linearise_at=xw, source=source, zmask=(z, np.asarray(used, bool)))
        if not np.all(np.isfinite(run.p[lo:])):
            return None
        return offsets_sensitivity(run, shot, ch, used, xw, float(cfg.model.model_error), source)


def start_offsets(ch, info: dict):
    """The channels with the batch start's offset estimates (``info``'s
    ``init_offsets_V`` and ``init_offsets_std_V``, from
    :meth:`BatchStart.attempt` with ``offsets``) added to their offsets:
    the offsets in force become the batch start's (``offset_kind`` ``batch
    start``), with the estimates' std as ``offset_std`` (which
    :meth:`~magfilter.preprocess.Channels.with_offset_noise` then carries
    in the noise), replacing whatever std the channels had.  The causal
    filter takes them as exact from its start on, as it takes a
    pre-trigger's.

    Parameters
    ----------
    ch : Channels
    info : dict

    Returns
    -------
    Channels
    """
    return ch.with_offsets(ch.offset + np.asarray(info["init_offsets_V"], float),
                           np.asarray(info["init_offsets_std_V"], float), "batch start",
                           f"batch start (unknowns of its fit from sample {info['init_window_first']}; "
                           f"{ch.offset_source})")


def scan_start(shot: Shot, ch, cfg: Config, source: Measurement | None = None, note: dict | None = None
               ) -> tuple[tuple[int, np.ndarray, np.ndarray], dict, tuple] | None:
    """The whole-record form of the causal start: :meth:`BatchStart.attempt` at
    every ``[seed] start_stride``-th sample from the trigger on, the first
    accepted (each attempt's voltages are the samples before it only; the
    channel analysis ``ch`` is the caller's, the whole record's from
    :func:`filter_shot`), with its :attr:`BatchStart.lead`; or None.  The
    attempts are capped as :class:`BatchStart` says; ``note`` (a dict), if
    given, receives ``auto_start_cap`` when the cap acted and none was
    accepted."""
    w = int(cfg.seed.init_window)
    first = max(int(ch.trigger), 0)
    search = BatchStart(cfg, source)
    for end in range(first + 2 * w - 1, shot.n_samples - 1, int(cfg.seed.start_stride)):
        got = search.attempt(shot, ch, end, first)
        if got is not None:
            return (*got, search.lead)
    if note is not None and search.cap_note():
        note["auto_start_cap"] = search.cap_note()
    return None


def start_state(shot: Shot, ch, cfg: Config, source: Measurement | None = None
                ) -> tuple[int, np.ndarray, np.ndarray, dict, tuple | None]:
    """The filters' start on a whole record: the shot's prior, else (``[seed]
    start = "batch"``) :func:`scan_start`, else the pointwise seed
    (:func:`~magfilter.estimators.seed.initial_state`; ``init_source``
    "pointwise", also when the batch start found none; ``auto_start_cap``
    when the batch start's attempts were capped).  Returns ``k0, x0,
    p0, info`` and the batch start's window trajectory
    (:attr:`FilterRun.lead`; None for the others)."""
    note: dict = {}
    if shot.prior is None and cfg.seed.start == "batch":
        got = scan_start(shot, ch, cfg, source, note)
        if got is not None:
            return (*got[0], got[1], got[2])
    k0, x0, p0, info = initial_state(shot, cfg, ch)
    info["init_source"] = "prior" if shot.prior is not None else "pointwise"
    info["auto_init"] = pointwise_why(k0, shot.prior is not None, cfg.seed.start)
    info.update(note)
    return k0, x0, p0, info, None


def pointwise_why(k0: int, prior: bool, mode: str) -> str:
    if prior:
        return "the shot's prior at sample 0"
    return f"pointwise seed at sample {k0} (" + ("[seed] start = pointwise)" if mode == "pointwise" else
                                                 "no batch start was determined before it)")


def offset_noise_said(ch, fch) -> str:
    """What :meth:`~magfilter.preprocess.Channels.with_offset_noise` did to
    the filter's measurement noise (the ``auto_offset_noise`` track attr).

    Parameters
    ----------
    ch, fch : Channels
        The channel analysis and the copy the filter runs with.
    """
    if not fch.offset_noise:
        return ("no offsets in force (none measured or estimated): noise as analysed"
                if ch.offset_kind == "none" else "noise as analysed (the offsets' estimate gave no std)")
    rise = fch.noise / np.sqrt(np.maximum(fch.noise ** 2 - fch.offset_std ** 2, 1e-300))
    return (f"the offsets' std carried in the measurement noise ({fch.offset_kind}'s; noise "
            f"x{np.median(rise):.3g} median, x{np.max(rise):.3g} largest)")


def far_field_said(ch) -> str:
    """What :func:`~magfilter.preprocess.far_field_offsets` did, or why it
    did nothing (the ``auto_offsets_far_field`` track attr).

    Parameters
    ----------
    ch : Channels
        The channels the filter runs with (after
        :func:`~magfilter.preprocess.far_field_offsets`).
    """
    if ch.far_field_V is None:
        if not ch.offsets_measured:
            why = "no pre-trigger measured offsets"
        elif ch.offset_kind != "pretrigger":
            why = f"the pre-trigger's offsets are not in force ({ch.offset_kind}: {ch.offset_source})"
        else:
            why = "the start is not finite, lies inside the pre-trigger or predicts no finite field there"
        return f"not removed ({why})"
    rel = np.abs(ch.far_field_V) / ch.offset_std
    return (f"the far field in the {ch.n_pretrigger}-sample pre-trigger, predicted from the start, taken out "
            f"of the offsets (median {np.median(rel):.3g}, largest {np.max(rel):.3g} of the corrected offsets' "
            f"std)")


def filter_shot(shot: Shot, cfg: Config, progress: bool = False, ch=None, ch_info: dict | None = None,
                consider: bool = False) -> tuple[FilterRun, float, float, object]:
    """Initialise (:func:`start_state`: the batch start as soon as the data
    determine the state, else the pointwise seed), optionally estimate q,
    and run the filter.

    Divergence recovery (``[ukf] recoveries`` times at most): when the NIS of
    a trailing ``divergence_window`` leaves its chi-square bound at
    :data:`RECOVER_PROB`, the
    filter is seeded again from the record after that window
    (:func:`reseed`) and rerun from there, unless the new run diverges too
    within two windows of its seed (then the model is wrong, not the seed:
    miscalibrated gains, say, and the first run is kept); the samples before the new seed
    are then not the causal filter's (the smoother's backward pass covers
    them).  ``auto_recoveries`` counts the restarts, ``auto_recovery_samples``
    lists where they began.

    ``ch`` is the channel analysis to filter with, decided above the
    estimators (:func:`magfilter.estimators.offsets.shot_channels`: with the
    offsets a pre-trigger did not measure), ``ch_info`` what it decided
    (track attrs); default: :func:`~magfilter.health.channels_of`, offsets
    from the pre-trigger only.

    The filter takes the offsets as exact: it runs with
    :meth:`~magfilter.preprocess.Channels.with_offset_noise` (their std in
    each channel's noise; ``auto_offset_noise`` says so).

    ``consider``: the caller publishes the offsets' consider term
    (fixedlag, the whole-record ukf path): a batch start fitted about
    offsets taken as exact then hands its own sensitivity to them to the
    run (``start_sensitivity``, :func:`consider_start`; ``auto_consider_start``
    says which rule ran); else (rts, the graph) it is not worked out.

    Returns the run, the q values used, and the channel analysis (without
    the offsets' std in its noise).
    """
    ch = channels_of(shot, cfg) if ch is None else ch
    k0, x0, p0, info, lead = start_state(shot, ch, cfg, source_model(shot, cfg)[0])
    start_pass = info.pop("init_offsets_sensitivity", None)   # (the pass to make, not a track attr)
    sens0 = None
    if consider and start_pass is not None:
        sens0, info["auto_consider_start"] = consider_start(start_pass, cfg)
    info.update(ch_info or {})
    source, sinfo = source_model(shot, cfg, x0[:3], x0[3:6])
    info.update(sinfo)
    qa, qd = float(cfg.model.q_accel), float(cfg.model.q_dipole)
    from ..preprocess import far_field_offsets

    # the filter takes the offsets as exact: less the far field in the pre-trigger, their std in the noise
    ch = far_field_offsets(shot, ch, k0, x0, p0)
    fch = ch.with_offset_noise()
    info["auto_offset_noise"] = offset_noise_said(ch, fch)
    info["auto_offsets_far_field"] = far_field_said(ch)
    if cfg.model.estimate_noise:
        qa, qd, qinfo = estimate_process_noise(shot, (k0, x0, p0), fch, cfg, progress, source)
        info.update(qinfo)
    opts = filter_options(cfg)
    opts["source"] = source
    run = run_filter(shot, qa, qd, (k0, x0, p0), fch, **opts)
    run.lead, run.start_sensitivity = lead, sens0
    window = int(cfg.ukf.divergence_window)
    starts = []
    for _ in range(int(cfg.ukf.recoveries)):
        j = first_divergence(run, window, RECOVER_PROB)
        if j is None:
            break
        seed = reseed(shot, ch, cfg, max(j, run.k0 + 1), source)
        if seed is None or seed[0] >= shot.n_samples - 1:
            break
        again = run_filter(shot, qa, qd, seed, fch, **opts)
        j2 = first_divergence(again, window, RECOVER_PROB)
        if j2 is not None and j2 < again.k0 + 2 * window:
            break                   # it diverges again at once: the model, not the seed, is wrong
        starts.append(seed[0])
        run = again                 # (its lead is not kept: the samples before the re-seed are the old run's)
    info["auto_recoveries"] = len(starts)
    info["auto_recovery_samples"] = ",".join(map(str, starts))
    if starts:
        info["init_sample"] = run.k0
    run.info.update(info)
    run.source = source
    return run, qa, qd, ch
