"""GTSAM factor-graph smoother: batch (``graph``) and causal fixed-lag (``fixedlag``).

Factors (GTSAM keeps them apart from the Values and the optimiser, and so
does this file):

- one 12-vector variable per processed sample, in a scaled state
  ``s_k = x_k / scale_k``: for the batch graph ``scale_k`` is the RTS
  smoother's standard deviation of each component at that sample, so every
  variable is of order one around the solution (the state spans nine orders
  of magnitude, and a weakly determined sample would otherwise make the
  elimination numerically indeterminate); the fixed-lag smoother uses
  :func:`magfilter.models.state_scale`;
- a prior on the seed sample: the pointwise seed, the same as the UKF's; the
  batch graph's variables start earlier, at the trigger, where the RTS track
  (its initial values) reaches back by the backward pass
  (:func:`magfilter.estimators.trajectory.extend_backward`);
- a motion factor between consecutive samples, ``s_{k+1} - F s_k`` with
  noise ``Q`` from the same discretised process model as the UKF; with
  ``[graph] drag_model = "poncelet"`` the intervals inside the target (from
  the RTS track, :func:`inside_fractions`) add Poncelet's drag
  ``dv/dt = -(c0 + c2 |v|^2) v/|v|`` (:func:`_drag_motion_factor`), ``(c0,
  c2)`` one more shot-wide variable started from the RTS track's drag-law fit,
  and the white acceleration is then ``[graph] drag_q_accel`` (what the law
  leaves out); the track's ``/mechanics`` c0 and c2 are then that variable
  and its marginal covariance; where the source is a multipole of unknown
  shape, the tracked magnetic centre need not be the point the drag law
  moves (a nosed body's is ahead of it): one more shot-wide variable, the
  lever ``d`` (``LEVER``, prior 0 +- 0.1 m, then by default re-solved under
  the prior from the body's fore-aft asymmetry, :func:`lever_shape_prior`),
  puts that reference point at
  ``p - d m/|m|``, and inside the target (its planes widened by
  ``WINDOW_MARGIN``) the motion factors and the law's window act on it
  (:func:`_lever_motion_factor`; the track's ``lever_offset_m`` and its
  std): the window's timing and the axis's rotation determine ``d``; there
  the window's edges are ramps ``WINDOW_RAMP`` samples' travel wide
  (:func:`lever_edges`), so that the linearisation sees the crossing move
  over a sample;
- a coil-voltage factor per sample, ``w (h(x_k) - z_k)`` over the channels
  present at that sample (whitened voltages), with the analytic Jacobian of
  :mod:`magfilter.physics`; ``w`` are per-channel Huber weights (iteratively
  reweighted least squares: the weights are refreshed from the residuals at
  every iteration, so one spiky channel is down-weighted, not the sample);
- the source model (``[model] source``, :mod:`magfilter.physics`): the point
  dipole, an axial multipole whose shape coefficients ``c_3 .. c_7``
  (``SHAPE_ORDERS``; ``c_2 = 0`` puts the position at the body's magnetic
  centre) are one more shot-wide variable (prior 0 +- ``SHAPE_PRIOR``) estimated with the
  track, or the exact cylinder of the shot's ``magnet_length`` and
  ``magnet_diameter``; coils with a ``radius`` read the disc average.  By
  default (``auto``) a shot with a magnet size uses the cylinder unless the
  data contradict it (:func:`_given_size_check`, run on every batch graph's
  cylinder except under ``motion = white_jerk``, not in the fixed-lag
  smoother: the multipole of unknown shape is then used; the track's
  ``auto_source_check`` says what was found), any other
  the dipole unless a score test at its solution says the shot needs the
  multipole (:func:`score_test`), judged against its own null measured by a
  parametric bootstrap at the dipole's solution (:func:`_null_test`,
  :func:`score_null`; the track's ``auto_source_model`` says what was
  chosen, with the statistic, the null and the shape coefficients);
- shot-wide calibration variables, every coil's DC offset (in noise units,
  prior 0 +- ``offset_prior``; where a quiet pre-trigger of n samples
  measured them, prior 0 +- 1/sqrt(n) around that measurement unless
  ``[graph] pretrigger_offsets = "fixed"``: the mean's error is the same on
  every sample, so taken as exact it made the bands overconfident) and gain (prior 1 +- ``gain_prior``), which
  enter every voltage factor as ``g h(x) + o``.  ``[graph] calibrate``:
  ``true`` both, ``false`` neither, ``"offsets"`` the offsets only, and
  ``"auto"`` (default) decides from the data: the offsets are variables
  when no quiet pre-trigger measured them (``Channels.offset_source``); the
  gains only when asked.  ``"test"`` is ``"auto"`` plus a likelihood-ratio
  test for the gains: the graph with gains is solved too and kept when
  twice its drop in error (a chi-square with one degree of freedom per coil
  under "no gain error") exceeds the chi-square's 99.9 % point.  It is not
  the default because it false-alarms: on the clean straight_yaw shot the
  ratio is 143 against 51 for 24 coils (the Huber-reweighted errors are not
  a Gaussian likelihood), and the gains then cost accuracy (0.43 mm against
  0.20 mm).  What was decided is the track's
  ``auto_calibration`` attr.

The batch solve drives Levenberg-Marquardt itself: ``graph.linearize``
(linear in the number of factors), a damped linear solve of the Gaussian
factor graph, ``retract``; gtsam's own optimisers take time quadratic in the
number of Python CustomFactors (measured in the issue).  Covariances are the
marginals of the Bayes tree from a QR elimination of the final
linearisation (what ``gtsam.Marginals`` computes, but ``Marginals``
eliminates by Cholesky, which long shots make numerically indeterminate).

The fixed-lag variant feeds the same factors to
``gtsam.IncrementalFixedLagSmoother`` sample by sample; each sample's output
is its estimate and marginal covariance ``lag`` seconds later.
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Callable

import gtsam
import numpy as np
from tqdm import tqdm

from ..config import Config, as_config
from ..data import MagfilterError, Shot, Track
from ..health import channels_of
from ..measurement import Observations
from ..models import Q_DIPOLE_POINT_FLOOR, scaled_dynamics, state_scale
from ..physics import (
    BORE_DIAMETER,
    ORDER_SCALE,
    SHAPE_PRIOR,
    Measurement,
    cylinder_multipole,
    disc_order,
    jacobian_kernel,
    source_kernel,
    voltages_kernel,
)
from . import common, kalman, smoothing, trajectory
from .common import make_track
from .seed import initial_state

NAME = "graph"


def X(k: int) -> int:
    """Key of the state at sample k."""
    return gtsam.symbol("x", k)


OFFSET, GAIN, SHAPE = gtsam.symbol("o", 0), gtsam.symbol("g", 0), gtsam.symbol("c", 0)

SHAPE_ORDERS = np.array([3, 4, 5, 6, 7])
"""The multipole orders whose shape coefficients the graph estimates with the
track when the body's size is not given (rts keeps
:data:`magfilter.physics.SHAPE_ORDERS`, 3-5).  ``c_2 = 0``: the position is
the body's magnetic centre.  Orders 6 and 7 (the highest the kernels
evaluate) are measured at seeds 3, 5, 7 on afrl_projectile and afrl_nosed
(benchmarks/results/finite_magnet.md, session 9): at 0.1 % noise the 95 %
coverage of the draws that missed went 0.81 -> 1.00 and 0.68 -> 1.00 (the
nosed body's at 1 % 0.63 -> 0.79), the error over the three draws 0.086 ->
0.081 mm and 0.132 -> 0.131 mm, at 0-45 % more CPU time a shot.  They were
not the cure for the nosed body's along-track speed error with the drag law
(its excess over the point dipole, 1.6x at 0.1 %): that came from the
motion model, the drag law's target window and lever arm referred to a
point 10 mm behind the magnetic centre the graph tracks, and is what the
lever (``LEVER``) mends (finite_magnet.md, session 10)."""
SHAPE_SCALE = ORDER_SCALE[SHAPE_ORDERS]
"""Scale of the estimated ``c_3 .. c_7`` (:data:`magfilter.physics.ORDER_SCALE`,
m^2 .. m^6): the unknown is ``c / SHAPE_SCALE``,
prior 0 +- ``SHAPE_PRIOR``."""



def _checked(err: np.ndarray, jacs: list[np.ndarray], widths: list[int]) -> np.ndarray:
    """Shapes that gtsam's CustomFactor would otherwise crash on (a 2-D error,
    a 1-D Jacobian) or accept silently (a wrong width)."""
    if err.ndim != 1:
        raise ValueError(f"factor error must be 1-D, got shape {err.shape}")
    for j, w in zip(jacs, widths):
        if j.ndim != 2 or j.shape != (err.size, w):
            raise ValueError(f"factor Jacobian has shape {j.shape}, expected {(err.size, w)}")
    return err


class _Model:
    """Whitened voltage model of one shot in scaled coordinates."""

    def __init__(self, shot: Shot, ch, scale: np.ndarray, robust: str, k: float, calibrate: bool,
                 gains: bool | None = None, source: Measurement | None = None):
        """``scale`` is (N, 12): each sample's scale; ``calibrate`` turns on
        the offset variables, ``gains`` (default: as ``calibrate``) the gains;
        ``source`` a :class:`~magfilter.physics.Measurement` of whitened
        voltages (None: the point dipole's own kernels)."""
        obs = Observations(shot.coils, ch)           # the shot's one measurement object
        self.z, self.mask = obs.record(shot.voltage)
        self.pos_t, self.axis_t, self.sens = obs.position_t, obs.axis_t, obs.sensitivity
        self.scale = scale
        if robust not in ("huber", "cauchy", "none"):
            raise ValueError(f"graph.robust must be huber, cauchy or none, got {robust!r}")
        self.robust, self.k = robust, float(k)
        self.calibrate = bool(calibrate)
        self.gains = self.calibrate if gains is None else bool(gains) and self.calibrate
        self.weights = np.ones_like(self.z)
        # set by the caller where used: the relative model-error floor ([model] model_error),
        # the offset variables' prior std (a pre-trigger's 1/sqrt(n); None: [graph] offset_prior)
        # and each interval's fraction inside the target for the drag law (None: no drag law)
        self.model_error = 0.0
        self.offset_sigma: np.ndarray | None = None
        # the rest model ([ukf] smoother_rest = "hold"): the first sample at rest after the graph's
        # last (its state held there, the later samples measuring the offsets; None: no rest model)
        self.rest_hold: int | None = None
        self.drag_fraction: np.ndarray | None = None
        # the lever (set by the caller where used: a multipole with the drag law): each interval's
        # drag-law window is the reference point's, evaluated at the current estimate where True
        self.lever_window: np.ndarray | None = None
        # the drag law's window for the lever's factors: (entry_x, exit_x, entry ramp, exit ramp)
        self.lever_edges: tuple[float, float, float, float] | None = None
        # the lever's prior std (scaled; LEVER_HELD: held at 0, lever_earns_place)
        self.lever_prior = LEVER_PRIOR
        self._v = np.empty((1, self.z.shape[1]))
        self._j = np.empty((1, self.z.shape[1], 12))
        self.source = source
        self.n_shape = SHAPE_ORDERS.size if source is not None and source.n_params else 0
        width = int(SHAPE_ORDERS.max()) - 1        # c_2 .. c_(highest estimated order)
        self._params = np.zeros((1, width))
        self._jp = np.empty((1, self.z.shape[1], width if self.n_shape else 0))

    def predict(self, k: int, s: np.ndarray, jac: bool,
                shape: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray | None]:
        """Whitened voltages of sample ``k`` at scaled state ``s`` (and scaled
        shape coefficients), with the Jacobian ``[d/ds, d/dshape]``."""
        x = (s * self.scale[k])[None]
        if self.source is not None:
            me = self.source
            params = me.params
            if self.n_shape:
                params = self._params
                params[0, SHAPE_ORDERS - 2] = 0.0 if shape is None else shape * SHAPE_SCALE
            source_kernel(x, me.points, me.weights, me.axis, me.sensitivity, me.code, params, jac,
                          self._v, self._j, self._jp)
            if not jac:
                return self._v[0].copy(), None
            hj = self._j[0] * self.scale[k][None]
            if self.n_shape:
                hj = np.concatenate([hj, self._jp[0][:, SHAPE_ORDERS - 2] * SHAPE_SCALE[None]], axis=1)
            return self._v[0].copy(), hj
        voltages_kernel(x, self.pos_t, self.axis_t, self.sens, self._v)
        if not jac:
            return self._v[0].copy(), None
        jacobian_kernel(x, self.pos_t, self.axis_t, self.sens, self._j)
        return self._v[0].copy(), self._j[0] * self.scale[k][None]

    def residual(self, k: int, s: np.ndarray, off: np.ndarray | None, gain: np.ndarray | None,
                 jac: bool, shape: np.ndarray | None = None) -> tuple[np.ndarray, list[np.ndarray]]:
        use = self.mask[k]
        h, hj = self.predict(k, s, jac, shape)
        g = np.ones_like(h) if gain is None else gain
        o = np.zeros_like(h) if off is None else off
        w = np.sqrt(self.weights[k])[use]
        r = w * (g * h + o - self.z[k])[use]
        jacs = []
        if jac:
            jh = w[:, None] * (g[:, None] * hj)[use]
            jacs.append(jh[:, :12])
            if self.n_shape:
                jacs.append(jh[:, 12:])
            if self.calibrate:
                c = h.size
                jacs.append(np.diag(w) @ np.eye(c)[use])
                if self.gains:
                    jacs.append(np.diag(w) @ np.diag(h)[use])
        return r, jacs

    def reweight(self, states: dict[int, np.ndarray], off, gain, shape: np.ndarray | None = None) -> int:
        """Robust weights from the current residuals (Huber: ``min(1, k/|r|)``;
        Cauchy: ``1 / (1 + (r/k)^2)``), with the model-error floor
        (``[model] model_error``, the variance ``1 + (model_error h)^2`` in
        noise units, ``h`` the predicted voltage, fixed at each iterate);
        returns how many are below 0.99."""
        me = float(self.model_error)
        if self.robust == "none" and me == 0.0:
            return 0
        for j, s in states.items():
            h, _ = self.predict(j, s, False, shape)
            g = np.ones_like(h) if gain is None else gain
            o = np.zeros_like(h) if off is None else off
            var = 1.0 + (me * g * h) ** 2
            a = np.abs(g * h + o - self.z[j]) / np.sqrt(var)
            if self.robust == "huber":
                w = np.where(a > self.k, self.k / np.maximum(a, 1e-300), 1.0)
            elif self.robust == "cauchy":
                w = 1.0 / (1.0 + (a / self.k) ** 2)
            else:
                w = np.ones_like(a)
            self.weights[j] = w / var
        return int((self.weights[list(states)] < 0.99).sum())


def _voltage_factor(model: _Model, k: int) -> gtsam.CustomFactor:
    keys = [X(k)] + ([SHAPE] if model.n_shape else []) + ([OFFSET] if model.calibrate else []) + \
        ([GAIN] if model.gains else [])
    m = int(model.mask[k].sum())

    def error(this, values, H):
        s = values.atVector(X(k))
        off = values.atVector(OFFSET) if model.calibrate else None
        gain = values.atVector(GAIN) if model.gains else None
        shape = values.atVector(SHAPE) if model.n_shape else None
        r, jacs = model.residual(k, s, off, gain, H is not None, shape)
        if H is not None:
            widths = [12] + ([model.n_shape] if model.n_shape else []) + \
                [model.z.shape[1]] * (int(model.calibrate) + int(model.gains))
            _checked(r, jacs, widths)
            for i, j in enumerate(jacs):
                H[i] = j
        return _checked(r, [], [])

    return gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(m), keys, error)


def _rest_factor(k: int) -> gtsam.CustomFactor:
    """The rest model's pseudo-measurement on ``X(k)``: velocity and moment
    rate zero, std :data:`~magfilter.estimators.trajectory.REST_PSEUDO_STD` in the
    graph's scaled states (units of the RTS track's std there)."""
    idx = trajectory.AT_REST
    sel = np.zeros((idx.size, 12))
    sel[np.arange(idx.size), idx] = 1.0

    def error(this, values, H):
        s = values.atVector(X(k))
        if H is not None:
            H[0] = sel
        return s[idx]

    return gtsam.CustomFactor(gtsam.noiseModel.Isotropic.Sigma(idx.size, trajectory.REST_PSEUDO_STD), [X(k)], error)


def _motion_factor(k: int, fs: np.ndarray, qs: np.ndarray) -> gtsam.CustomFactor:
    """``s_{k+1} - F s_k`` with noise Q (both in the scaled states)."""
    def error(this, values, H):
        a, b = values.atVector(X(k)), values.atVector(X(k + 1))
        if H is not None:
            H[0] = -fs
            H[1] = np.eye(12)
        return b - fs @ a

    return gtsam.CustomFactor(gtsam.noiseModel.Gaussian.Covariance(qs), [X(k), X(k + 1)], error)


DRAG = gtsam.symbol("d", 0)
DRAG_SCALE = np.array([1e4, 0.1])
"""Scale of the drag-law variable ``(c0, c2)`` (m/s^2, 1/m): the shot-wide
variable is ``(c0, c2) / DRAG_SCALE``."""
DRAG_PRIOR = 1e3
"""Prior standard deviation of the scaled drag-law variable (about 0 +- 1e7
m/s^2 and 0 +- 100 1/m: no information, it only keeps a shot that never
enters the target determined)."""


C0_BOUND_SIGMA = 1e-3
"""Width of the one-sided factor on the scaled c0 (``[graph] drag_c0_bound =
"hinge"``, :func:`_c0_bound_factor`): 1e-3 of ``DRAG_SCALE``, 10 m/s^2."""


def _c0_bound_factor() -> gtsam.CustomFactor:
    """The physical bound ``c0 >= 0`` on the drag variable as a one-sided
    (hinge) factor, GTSAM's ``BoundingConstraint`` written as a
    CustomFactor: error ``min(c0, 0) / C0_BOUND_SIGMA`` (scaled c0), flat
    (error and Jacobian 0) for ``c0 >= 0``.  A solution resting below the
    bound sits ``C0_BOUND_SIGMA^2`` times the data's pull under it;
    :func:`batch` puts it on the bound before the marginals, where the
    factor is flat, so c0's std is the data's curvature there (as
    :func:`magfilter.mechanics.gls_fit`'s bounded fit)."""

    def error(this, values, H):
        c0 = float(values.atVector(DRAG)[0])
        if H is not None:
            H[0] = np.array([[1.0 / C0_BOUND_SIGMA if c0 < 0.0 else 0.0, 0.0]])
        return np.array([min(c0, 0.0) / C0_BOUND_SIGMA])

    return gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(1), [DRAG], error)


def poncelet_acceleration(v: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Poncelet's drag ``a = -(c0 + c2 |v|^2) v / |v|`` and its Jacobians.

    Parameters
    ----------
    v : (3,) array, m/s
    c : (2,) array, ``(c0, c2)`` in m/s^2 and 1/m

    Returns
    -------
    a : (3,) array, m/s^2
    da_dv : (3, 3) array
    da_dc : (3, 2) array
    """
    s = float(np.linalg.norm(v))
    if s <= 0.0:
        return np.zeros(3), np.zeros((3, 3)), np.zeros((3, 2))
    u = v / s
    c0, c2 = float(c[0]), float(c[1])
    a = -(c0 + c2 * s * s) * u
    da_dv = -(c0 / s + c2 * s) * np.eye(3) - (c2 * s - c0 / s) * np.outer(u, u)
    da_dc = np.c_[-u, -s * s * u]
    return a, da_dv, da_dc


def _drag_motion_factor(k: int, fs: np.ndarray, qs: np.ndarray, dt: float, frac: float,
                        scale_a: np.ndarray, scale_b: np.ndarray) -> gtsam.CustomFactor:
    """The motion factor with Poncelet's law inside the target:
    ``s_{k+1} - F s_k - u / scale_{k+1}``, where ``u`` adds the drag's mean
    acceleration over the interval (the trapezoid of its values at both
    ends, times ``frac``, the interval's fraction inside the target) to the
    velocity (``dt``), and to the position its double integral for an
    acceleration linear over the interval, ``dt^2 (2 a_k + a_{k+1}) / 6``
    (the trapezoid ``dt^2 (a_k + a_{k+1}) / 4`` is off by ``dt^3 a' / 12``, at
    sand_poncelet's entry 2e-8 m a sample: the size of the position's own
    process noise once the white acceleration left with the law is as small
    as the law's fit asks, see :func:`select_noise`); keys ``x_k, x_{k+1}`` and
    the shot-wide drag variable."""
    gpa, gpb = frac * dt * dt / 3.0 / scale_b[0:3], frac * dt * dt / 6.0 / scale_b[0:3]
    gv = frac * 0.5 * dt / scale_b[3:6]

    def error(this, values, H):
        a, b = values.atVector(X(k)), values.atVector(X(k + 1))
        c = values.atVector(DRAG) * DRAG_SCALE
        acc_a, dva, dca = poncelet_acceleration(a[3:6] * scale_a[3:6], c)
        acc_b, dvb, dcb = poncelet_acceleration(b[3:6] * scale_b[3:6], c)
        u = np.zeros(12)
        u[0:3], u[3:6] = gpa * acc_a + gpb * acc_b, gv * (acc_a + acc_b)
        if H is not None:
            ja, jb = -fs.copy(), np.eye(12)
            ja[0:3, 3:6] -= gpa[:, None] * dva * scale_a[None, 3:6]
            ja[3:6, 3:6] -= gv[:, None] * dva * scale_a[None, 3:6]
            jb[0:3, 3:6] -= gpb[:, None] * dvb * scale_b[None, 3:6]
            jb[3:6, 3:6] -= gv[:, None] * dvb * scale_b[None, 3:6]
            jc = np.zeros((12, 2))
            jc[0:3] = -(gpa[:, None] * dca + gpb[:, None] * dcb) * DRAG_SCALE[None]
            jc[3:6] = -gv[:, None] * (dca + dcb) * DRAG_SCALE[None]
            H[0], H[1], H[2] = ja, jb, jc
        return b - fs @ a - u

    return gtsam.CustomFactor(gtsam.noiseModel.Gaussian.Covariance(qs), [X(k), X(k + 1), DRAG], error)


LEVER = gtsam.symbol("l", 0)
LEVER_SCALE = 0.01
"""Scale (m) of the lever variable ``d``: the shot-wide variable is ``d / LEVER_SCALE``."""
LEVER_PRIOR = 10.0
"""Prior standard deviation of the scaled lever variable (0 +- 0.1 m: it only
keeps ``d`` determined on a shot where neither the body's rotation nor the
drag law's window timing says where the reference point is)."""
LEVER_HELD = 1e-6
"""Prior standard deviation of the scaled lever variable where the lever is
held at 0 (:func:`lever_earns_place` found it not worth its place): ``d`` to
1e-8 m, the same graph and window otherwise."""


def lever_earns_place(drop: float, lever_var: float, prior_std: float = LEVER_PRIOR * LEVER_SCALE
                      ) -> tuple[bool, float]:
    """Whether the lever ``d`` stays estimated, or is held at 0 (its
    reference point at the magnetic centre, as for a uniform body): its Bayes
    factor against ``d = 0`` (Laplace approximation at the two solutions, as
    :func:`magfilter.estimators.trajectory.multipole_earns_place` for the shape),
    ``2 ln B = drop - ln(prior_std^2 / lever_var)``, must exceed 0.

    The lever is one more way for the drag law's window to move: at a low
    sample rate (few samples inside the target) it trades with ``c0`` and
    ``c2``, and a draw of the noise can carry it two of its std away from
    the truth; the axis's rotation inside the target then bends the tracked
    centre's path by ``d`` times the rotation (afrl_projectile, a uniform
    body, 35 kHz, 0.1 %, seed 3: ``d`` 4.0 +- 1.9 mm against 0, ``c0``
    -6.4e3 m/s^2, position 0.191 mm, 1.44x the point dipole's; with ``d``
    held at 0 0.145 mm, finite_magnet.md, session 16).  A lever the data
    determine (afrl_nosed at 0.1 %: 10 +- 1.2 mm, ``2 ln B`` about 60) is
    kept.

    Parameters
    ----------
    drop : float
        Cost (-2 log posterior) of the solution with ``d`` held at 0 minus
        that with ``d`` estimated.
    lever_var : float
        The estimated ``d``'s marginal variance (m^2).
    prior_std : float
        The lever's prior std (m; :data:`LEVER_PRIOR` scaled).

    Returns
    -------
    keep : bool
    two_log_b : float
    """
    two_log_b = float(drop) - float(np.log(prior_std ** 2 / lever_var)) if lever_var > 0.0 else -np.inf
    return bool(two_log_b > 0.0), two_log_b


LEVER_SHAPE_Z = 2.0
"""How many of its std the fore-aft coefficient ``c_4`` may lie from its
estimate in :func:`lever_shape_prior` (the asymmetry the data still allow)."""


def lever_shape_prior(c3: float, c4: float, c4_std: float, diameter: float = BORE_DIAMETER) -> float:
    """Prior std (m) of the lever ``d`` from the body's shape (``[graph]
    lever = "shape"``): the fore-aft asymmetry the data allow,
    ``(|c_4| + LEVER_SHAPE_Z std(c_4)) / c_3``, at most the body's
    half-length and :data:`LEVER_PRIOR` (scaled).

    ``d`` is the magnetic centre's offset from the drag law's point.  A body
    whose magnetisation is fore-aft symmetric about its magnetic centre has
    ``c_4 = 0`` and (as a uniform body) its magnetic centre at its middle:
    ``d = 0``.  An asymmetric one (a strong nose) has both: afrl_nosed's two
    cylinders give ``c_4 / c_3`` = -28 mm about the magnetic centre, 10 mm
    ahead of the body's middle (:func:`magfilter.physics.cylinders_multipole`).
    So ``|c_4| / c_3`` (a length: the body's skew) bounds the lever loosely,
    and where the data determine ``c_4`` near 0 they hold ``d`` near 0
    (afrl_projectile 0.1 %, where ``d`` alone is undetermined and wanders,
    finite_magnet.md session 16), while where ``c_4`` is not determined
    (1 % noise) or clearly not 0 (a nosed body at 0.1 %) ``d`` stays free.
    The half-length from ``c_3 = h^2 - 3 a^2 / 4`` of a uniform cylinder of
    radius ``a <= diameter / 2`` (:func:`magfilter.physics.cylinder_multipole`):
    ``h <= sqrt(c_3 + 3 diameter^2 / 16)``; the lever cannot take the
    magnetic centre off the body.

    Parameters
    ----------
    c3, c4 : float
        The estimated shape coefficients (m^2, m^3) about the magnetic centre.
    c4_std : float
        ``c_4``'s marginal std (m^3).
    diameter : float
        The widest body (m; :data:`magfilter.physics.BORE_DIAMETER`).

    Returns
    -------
    float
        The lever's prior std (m), in ``(0, LEVER_PRIOR * LEVER_SCALE]``;
        :data:`LEVER_PRIOR` scaled where ``c_3 <= 0`` or a figure is not finite.
    """
    top = LEVER_PRIOR * LEVER_SCALE
    if not (np.isfinite(c3) and np.isfinite(c4) and np.isfinite(c4_std)) or c3 <= 0.0:
        return top
    half = float(np.sqrt(c3 + 0.1875 * diameter ** 2))
    skew = (abs(float(c4)) + LEVER_SHAPE_Z * abs(float(c4_std))) / float(c3)
    return float(max(min(skew, half, top), LEVER_HELD * LEVER_SCALE))


WINDOW_MARGIN = 0.1
"""Distance (m) beyond each target plane, along the RTS track, over which
the lever's motion factors evaluate the drag law's window from the current
reference point (the offset may move the window by up to this much)."""


def reference_state(x: np.ndarray, d: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The state moved from the magnetic centre to the body's reference point
    ``d`` behind it on the moment's axis: position ``p - d m_hat`` and
    velocity ``v - d dm_hat/dt`` (moment and its rate unchanged), where
    ``m_hat = m / |m|`` and ``dm_hat/dt = (I - m_hat m_hat') mdot / |m|``.

    Parameters
    ----------
    x : (12,) array
        State at the magnetic centre (physical units).
    d : float
        Offset (m) of the magnetic centre ahead of the reference point along
        ``m_hat`` (the multipole's ``c_2 / 2`` about the reference point).

    Returns
    -------
    y : (12,) array
        The state at the reference point.
    dy_dx : (12, 12) array
    dy_dd : (12,) array
    """
    m, rho = x[6:9], x[9:12]
    nm = float(np.linalg.norm(m))
    y, jx, jd = x.copy(), np.eye(12), np.zeros(12)
    if nm <= 0.0:
        return y, jx, jd
    u = m / nm
    proj = np.eye(3) - np.outer(u, u)
    ud = proj @ rho / nm
    y[0:3] -= d * u
    y[3:6] -= d * ud
    jd[0:3], jd[3:6] = -u, -ud
    jx[0:3, 6:9] = -d * proj / nm
    jx[3:6, 6:9] = d * (float(u @ rho) * proj + np.outer(u, rho @ proj) + nm * np.outer(ud, u)) / nm ** 2
    jx[3:6, 9:12] = -d * proj / nm
    return y, jx, jd


WINDOW_RAMP = 3.0
"""Width of the lever's window edges, in samples' travel: inside the lever's
motion factors the drag law's window rises from 0 to 1 linearly over this many
samples' travel (the RTS track's at each plane, :func:`lever_edges`), centred
on the plane, instead of a step.  With a step the fraction of an interval is
piecewise linear in the reference point's position, and its derivative
vanishes on the interval next to the crossing, so a Levenberg-Marquardt step
that moves the crossing over a sample is not foreseen by the linearisation
and is refused: on afrl_nosed seed 5 at 1 % the final solve crept 3.7 ->
10.9 mm in ``d`` over its 30 iterations, the cap (finite_magnet.md, session
11).  One sample's ramp still left it creeping (the fraction's curvature,
``1 / (ramp x travel)``, against a lever that the data determine to 10 mm);
three converge.  The ramp keeps the law's impulse (the same in total, centred
on the plane) and spreads its onset with a standard deviation of
``WINDOW_RAMP / sqrt(12)`` = 0.87 samples, so the law starts 1.5 samples'
travel before the entry plane.  The ramp is in samples, not metres: its width
and its effect grow as the sample rate falls (``a sigma_t^2 / 2`` at
Poncelet's 2.7e5 m/s^2 on entry, widths at 750 m/s):

=========  ========  ===========  =====================
rate       sigma_t   position     ramp width
=========  ========  ===========  =====================
100 kHz    8.7 us    10 um        23 mm
50 kHz     17 us     41 um        45 mm
25 kHz     35 us     0.16 mm      90 mm
20 kHz     43 us     0.25 mm      0.11 m
12.5 kHz   69 us     0.65 mm      0.18 m (0.12 m exit)
=========  ========  ===========  =====================

At the low rates the data see it: on afrl_projectile at 12.5 kHz (0.1 %) the
cylinder's solution costs 2534 and 2108 more on the two intervals at the
entry under the ramped window than under the step (review 11, finding 2).
So a model with the lever is not nested in one without it (see
:func:`_given_size_check`, which runs its multipole without the lever)."""


def _ramp(x: float, plane: float, width: float) -> tuple[float, float]:
    """The window edge at ``plane`` (0 before, 1 after, linear over ``width``
    centred on it; a step where ``width`` is 0) and its integral from far
    before: ``(indicator(x), integral(x))``."""
    s = x - plane
    if width <= 0.0:
        return float(s > 0.0), max(s, 0.0)
    h = 0.5 * width
    if s <= -h:
        return 0.0, 0.0
    if s >= h:
        return 1.0, s
    return (s + h) / width, (s + h) ** 2 / (2.0 * width)


def window_fraction(xa: float, xb: float, entry_x: float, exit_x: float, entry_ramp: float = 0.0,
                    exit_ramp: float = 0.0) -> tuple[float, float, float]:
    """Fraction of the interval between positions ``xa`` and ``xb`` (along
    the flight line, linear in time) inside ``entry_x .. exit_x``
    (:func:`inside_fractions` for one interval where the ramps are 0), with
    its derivatives ``d/dxa``, ``d/dxb``.

    The window is ``r_entry(x) - r_exit(x)``, each edge a linear ramp of width
    ``entry_ramp``, ``exit_ramp`` (m) centred on its plane (:func:`_ramp`; a
    step where 0: the fraction is then piecewise linear, its derivatives 0
    where a plane is not inside the interval); the fraction is the window's
    mean over the interval, ``(W(xb) - W(xa)) / (xb - xa)`` with ``W`` its
    integral, so the fractions of consecutive intervals telescope to the
    window's integral whatever the ramps."""
    ia, wa = _ramp(xa, entry_x, entry_ramp)
    ib, wb = _ramp(xb, entry_x, entry_ramp)
    ja, va = _ramp(xa, exit_x, exit_ramp)
    jb, vb = _ramp(xb, exit_x, exit_ramp)
    if xb == xa:
        return ia - ja, 0.0, 0.0
    width = xb - xa
    frac = ((wb - vb) - (wa - va)) / width
    return frac, (frac - (ia - ja)) / width, ((ib - jb) - frac) / width


def lever_edges(x: np.ndarray, entry_x: float, exit_x: float) -> tuple[float, float, float, float]:
    """The drag law's window for the lever's motion factors: ``(entry_x,
    exit_x, entry ramp, exit ramp)``, each ramp ``WINDOW_RAMP`` times the
    distance between the two samples of the track's positions ``x`` (N,, along
    the flight line) on either side of its plane (the first crossing; 0, a
    step, where the track does not cross it)."""
    ramps = []
    for plane in (entry_x, exit_x):
        with np.errstate(invalid="ignore"):
            side = x > plane
        k = np.flatnonzero(np.isfinite(x[:-1]) & np.isfinite(x[1:]) & (side[:-1] != side[1:]))
        ramps.append(WINDOW_RAMP * float(abs(x[k[0] + 1] - x[k[0]])) if k.size else 0.0)
    return float(entry_x), float(exit_x), ramps[0], ramps[1]


def _lever_motion_factor(k: int, fs: np.ndarray, qs: np.ndarray, dt: float, window: tuple[float, ...] | None,
                         scale_a: np.ndarray, scale_b: np.ndarray) -> gtsam.CustomFactor:
    """The motion factor of the body's reference point, where the tracked
    magnetic centre is ``d`` ahead of it on the moment's axis (``d`` the
    shot-wide lever variable): the constant-velocity model, and inside the
    drag law's window Poncelet's law (as :func:`_drag_motion_factor`), act on
    :func:`reference_state` of both ends, ``y_{k+1} - F y_k - u``; the
    window's fraction of the interval is the reference point's
    (:func:`window_fraction` of its x at both ends; ``window`` the target
    planes, None: no drag law on this interval).  Keys ``x_k, x_{k+1}``, the
    lever and (with a window) the drag variable."""
    f = fs * scale_b[:, None] / scale_a[None, :]          # F in physical units
    eye = np.eye(12)

    def error(this, values, H):
        xa, xb = values.atVector(X(k)) * scale_a, values.atVector(X(k + 1)) * scale_b
        d = float(values.atVector(LEVER)[0]) * LEVER_SCALE
        ya, jya, jda = reference_state(xa, d)
        yb, jyb, jdb = reference_state(xb, d)
        e = yb - f @ ya
        ea, eb = -f.copy(), eye.copy()          # de/dya, de/dyb
        if window is not None:
            c = values.atVector(DRAG) * DRAG_SCALE
            frac, dfa, dfb = window_fraction(ya[0], yb[0], *window)
            acc_a, dva, dca = poncelet_acceleration(ya[3:6], c)
            acc_b, dvb, dcb = poncelet_acceleration(yb[3:6], c)
            u1 = np.zeros(12)                   # u per unit fraction
            u1[0:3] = dt * dt * (acc_a / 3.0 + acc_b / 6.0)
            u1[3:6] = 0.5 * dt * (acc_a + acc_b)
            e = e - frac * u1
            if H is not None:
                ea[0:3, 3:6] -= frac * dt * dt / 3.0 * dva
                ea[3:6, 3:6] -= frac * 0.5 * dt * dva
                eb[0:3, 3:6] -= frac * dt * dt / 6.0 * dvb
                eb[3:6, 3:6] -= frac * 0.5 * dt * dvb
                ea[:, 0] -= u1 * dfa
                eb[:, 0] -= u1 * dfb
                jc = np.zeros((12, 2))
                jc[0:3] = -frac * dt * dt * (dca / 3.0 + dcb / 6.0)
                jc[3:6] = -frac * 0.5 * dt * (dca + dcb)
        if H is not None:
            H[0] = (ea @ jya) * scale_a[None, :] / scale_b[:, None]
            H[1] = (eb @ jyb) * scale_b[None, :] / scale_b[:, None]
            H[2] = ((ea @ jda + eb @ jdb) * LEVER_SCALE / scale_b)[:, None]
            if window is not None:
                H[3] = jc * DRAG_SCALE[None] / scale_b[:, None]
        return e / scale_b

    keys = [X(k), X(k + 1), LEVER] + ([DRAG] if window is not None else [])
    return gtsam.CustomFactor(gtsam.noiseModel.Gaussian.Covariance(qs), keys, error)


def A(k: int) -> int:
    """Key of the acceleration at sample k (``[graph] motion = "white_jerk"``)."""
    return gtsam.symbol("a", k)


ACC_SCALE = 1e4
"""Scale (m/s^2) of the acceleration variables: the variable is ``a / ACC_SCALE``."""
ACC_PRIOR = 100.0
"""Prior standard deviation of the first sample's scaled acceleration (0 +- 1e6
m/s^2: no information, it only keeps the chain determined)."""


def jerk_dynamics(dt: float, q_jerk: float, q_dipole: float, scale_a: np.ndarray,
                  scale_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(15, 15) F and Q of the white-jerk model in scaled states ``[x / scale,
    a / ACC_SCALE]``: on each axis ``(p, v, a)`` follow white jerk of spectral
    density ``q_jerk`` (m^2/s^5), exactly discretised,

        F = [[1, dt, dt^2/2], [0, 1, dt], [0, 0, 1]],
        Q = q [[dt^5/20, dt^4/8, dt^3/6], [dt^4/8, dt^3/3, dt^2/2], [dt^3/6, dt^2/2, dt]],

    and the moment block is the filters' own (:func:`magfilter.models.scaled_dynamics`
    with no white acceleration)."""
    f12, q12 = scaled_dynamics(dt, 0.0, q_dipole, scale_a, scale_b)
    f, q = np.zeros((15, 15)), np.zeros((15, 15))
    f[:12, :12], q[:12, :12] = f12, q12
    f[12:, 12:] = np.eye(3)
    m = q_jerk * np.array([[dt ** 5 / 20, dt ** 4 / 8, dt ** 3 / 6], [dt ** 4 / 8, dt ** 3 / 3, dt ** 2 / 2],
                           [dt ** 3 / 6, dt ** 2 / 2, dt]])
    for i in range(3):
        f[i, 12 + i] = 0.5 * dt * dt * ACC_SCALE / scale_b[i]
        f[3 + i, 12 + i] = dt * ACC_SCALE / scale_b[3 + i]
        idx = [i, 3 + i, 12 + i]
        sc = np.array([scale_b[i], scale_b[3 + i], ACC_SCALE])
        q[np.ix_(idx, idx)] = m / np.outer(sc, sc)
    return f, q


def _jerk_motion_factor(k: int, fs: np.ndarray, qs: np.ndarray) -> gtsam.CustomFactor:
    """``[s_{k+1}, a_{k+1}] - F [s_k, a_k]`` with noise Q (:func:`jerk_dynamics`)."""
    ha, hb = -fs[:, :12].copy(), -fs[:, 12:].copy()
    hc, hd = np.eye(15)[:, :12].copy(), np.eye(15)[:, 12:].copy()

    def error(this, values, H):
        a = np.r_[values.atVector(X(k)), values.atVector(A(k))]
        b = np.r_[values.atVector(X(k + 1)), values.atVector(A(k + 1))]
        if H is not None:
            H[0], H[1], H[2], H[3] = ha, hb, hc, hd
        return b - fs @ a

    return gtsam.CustomFactor(gtsam.noiseModel.Gaussian.Covariance(qs), [X(k), A(k), X(k + 1), A(k + 1)], error)


def inside_fractions(x: np.ndarray, speed: np.ndarray, entry_x: float, exit_x: float,
                     min_speed: float) -> np.ndarray:
    """Fraction of each sample interval ``k -> k+1`` spent between the target
    planes, from positions ``x`` (N,) along the flight line (linear
    interpolation at a crossing); 0 where either end is slower than
    ``min_speed`` (a projectile at rest feels no drag law).

    Returns
    -------
    (N-1,) array in [0, 1]
    """
    a, b = x[:-1], x[1:]
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    width = np.maximum(hi - lo, 1e-300)
    overlap = np.clip(np.minimum(hi, exit_x) - np.maximum(lo, entry_x), 0.0, None)
    frac = np.where(hi > lo, overlap / width, ((a > entry_x) & (a < exit_x)).astype(float))
    frac = np.where(np.isfinite(frac), frac, 0.0)
    slow = (np.nan_to_num(speed[:-1]) < min_speed) | (np.nan_to_num(speed[1:]) < min_speed)
    return np.where(slow, 0.0, np.clip(frac, 0.0, 1.0))


def _scaled_dynamics(dt: float, q_accel: float | np.ndarray, q_dipole: float, scale_a: np.ndarray | None,
                     scale_b: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """F and Q from state ``a = x_k / scale_a`` to ``b = x_{k+1} / scale_b``
    (:func:`magfilter.models.scaled_dynamics`, the filters' own; SI units
    where the scales are None).  ``q_accel`` is one density for the three
    axes or a (3,) array, one per axis x, y, z (``[graph] q_accel_select =
    "axis"``): axis i's (position, velocity) block of Q is then that of
    ``q_accel[i]`` (the blocks are linear in q and the axes do not mix)."""
    qa = np.asarray(q_accel, float)
    if qa.ndim == 0:
        return scaled_dynamics(dt, float(qa), q_dipole, scale_a, scale_b)
    f, q = scaled_dynamics(dt, 1.0, q_dipole, scale_a, scale_b)
    w = np.ones(12)
    w[0:3] = w[3:6] = np.sqrt(qa)
    return f, q * np.outer(w, w)


DIFFUSE_START = 1e3   # the seed sample's prior std over the filter's start std, without a shot prior


def _prior(k0: int, x0: np.ndarray, p0: np.ndarray, scale: np.ndarray) -> gtsam.PriorFactorVector:
    return gtsam.PriorFactorVector(X(k0), x0 / scale, gtsam.noiseModel.Gaussian.Covariance(p0 / np.outer(scale, scale)))


def build_graph(shot: Shot, model: _Model, init: tuple, q: tuple[float, float], cfg: Config,
                n: int, first: int | None = None) -> gtsam.NonlinearFactorGraph:
    """All factors of samples ``first .. n-1`` of a shot (see the module
    docstring), with the prior ``init = (k0, x0, p0)`` on sample ``k0``
    (``first`` defaults to ``k0``; earlier samples are the backward extension)."""
    k0, x0, p0 = init
    first = k0 if first is None else first
    g = gtsam.NonlinearFactorGraph()
    g.add(_prior(k0, x0, p0, model.scale[k0]))
    drag = model.drag_fraction
    jerk = float(cfg.graph.q_jerk) if cfg.graph.motion == "white_jerk" else 0.0
    if jerk:
        g.add(gtsam.PriorFactorVector(A(first), np.zeros(3), gtsam.noiseModel.Isotropic.Sigma(3, ACC_PRIOR)))
    for k in range(first, n):
        if k > first:
            dt = shot.time[k] - shot.time[k - 1]
            if jerk:
                g.add(_jerk_motion_factor(k - 1, *jerk_dynamics(dt, jerk, q[1], model.scale[k - 1], model.scale[k])))
                if model.mask[k].any():
                    g.add(_voltage_factor(model, k))
                continue
            f, qq = _scaled_dynamics(dt, *q, model.scale[k - 1], model.scale[k])
            if model.lever_window is not None and model.lever_window[k - 1]:
                g.add(_lever_motion_factor(k - 1, f, qq, dt, model.lever_edges, model.scale[k - 1],
                                           model.scale[k]))
            elif drag is not None and drag[k - 1] > 0.0:
                g.add(_drag_motion_factor(k - 1, f, qq, dt, float(drag[k - 1]), model.scale[k - 1], model.scale[k]))
            else:
                g.add(_motion_factor(k - 1, f, qq))
        if model.mask[k].any():
            g.add(_voltage_factor(model, k))
    if drag is not None:
        g.add(gtsam.PriorFactorVector(DRAG, np.zeros(2), gtsam.noiseModel.Isotropic.Sigma(2, DRAG_PRIOR)))
        if cfg.graph.drag_c0_bound == "hinge":
            g.add(_c0_bound_factor())
    if model.lever_window is not None:
        g.add(gtsam.PriorFactorVector(LEVER, np.zeros(1), gtsam.noiseModel.Isotropic.Sigma(1, model.lever_prior)))
    if model.n_shape:
        g.add(gtsam.PriorFactorVector(SHAPE, np.zeros(model.n_shape),
                                      gtsam.noiseModel.Isotropic.Sigma(model.n_shape, SHAPE_PRIOR)))
    if model.rest_hold is not None:
        g.add(_rest_factor(n - 1))
    if model.calibrate:
        c = shot.coils.position.shape[0]
        gc = cfg.graph
        sig = model.offset_sigma
        noise = (gtsam.noiseModel.Isotropic.Sigma(c, gc.offset_prior) if sig is None
                 else gtsam.noiseModel.Diagonal.Sigmas(np.asarray(sig, float)))
        g.add(gtsam.PriorFactorVector(OFFSET, np.zeros(c), noise))
        if model.rest_hold is not None:
            # a magnet at rest induces nothing: each later usable sample is its coil's offset plus noise
            count, total, _ = trajectory.rest_offsets(model.z, model.mask, model.rest_hold)
            have = count > 0
            if have.any():
                mean = np.where(have, total / np.maximum(count, 1.0), 0.0)
                sd = np.where(have, 1.0 / np.sqrt(np.maximum(count, 1.0)), 1e6)
                g.add(gtsam.PriorFactorVector(OFFSET, mean, gtsam.noiseModel.Diagonal.Sigmas(sd)))
        if model.gains:
            g.add(gtsam.PriorFactorVector(GAIN, np.ones(c), gtsam.noiseModel.Isotropic.Sigma(c, gc.gain_prior)))
    return g


def _inverse(info: np.ndarray) -> np.ndarray:
    """Covariance from an information matrix by a pseudo-inverse, equilibrated
    first: the variables' scales differ by orders of magnitude, and a
    pseudo-inverse of the raw matrix cuts directions by rounding."""
    d = np.sqrt(np.abs(np.diag(info)))
    d = np.where(d > 0, d, 1.0)
    return np.linalg.pinv(info / np.outer(d, d), hermitian=True) / np.outer(d, d)


def marginal_qr(bayes: gtsam.GaussianBayesTree, key: int) -> np.ndarray:
    """Marginal covariance of ``key`` from its marginal factor eliminated by
    QR (in the variables' scaled units)."""
    return _inverse(bayes.marginalFactor(key, gtsam.EliminateQR).information())


def marginal(bayes: gtsam.GaussianBayesTree, key: int) -> np.ndarray:
    """``bayes.marginalCovariance(key)``, or :func:`marginal_qr` where its
    Cholesky finds the marginal indeterminate (the white-jerk model's
    acceleration variables make it so)."""
    try:
        return bayes.marginalCovariance(key)
    except RuntimeError:
        return marginal_qr(bayes, key)


def joint_marginal(bayes: gtsam.GaussianBayesTree, keys: list[int]) -> np.ndarray:
    """Joint marginal covariance of ``keys`` (in that order, scaled units),
    from their joint factor graph eliminated by QR."""
    g = bayes.joint(list(keys), gtsam.EliminateQR)
    order = gtsam.Ordering()
    for key in keys:
        order.push_back(key)
    return _inverse(g.hessian(order)[0])


def motion_log_det(times: np.ndarray, q_accel: float | np.ndarray, q_dipole: float) -> float:
    """Half the sum of ``log det Q_k`` (SI units) of the motion factors
    between consecutive ``times``: the process noise's part of the marginal
    likelihood (:func:`log_evidence`; the states' scales add a constant).

    Parameters
    ----------
    times : (N,) array, s
    q_accel, q_dipole : float
        Spectral densities (m^2/s^3, A^2 m^4/s^3), both > 0; ``q_accel`` may
        be a (3,) array, one per axis (:func:`_scaled_dynamics`).
    """
    dts = np.diff(np.asarray(times, float))
    if dts.size == 0:
        return 0.0
    # the sample intervals are nearly all alike: one determinant per distinct interval
    uniq, counts = np.unique(np.round(dts / dts.max(), 9), return_counts=True)
    total = 0.0
    for u, c in zip(uniq, counts):
        q = _scaled_dynamics(float(u * dts.max()), q_accel, q_dipole, None, None)[1]
        d = np.sqrt(np.diag(q))
        sign, logdet = np.linalg.slogdet(q / np.outer(d, d))
        if sign <= 0 or not np.all(d > 0):
            raise ValueError("process noise not positive definite")
        total += c * 0.5 * (logdet + 2.0 * float(np.sum(np.log(d))))
    return float(total)


def log_evidence(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, times: np.ndarray,
                 q: tuple[float, float]) -> float:
    """Laplace approximation of the log marginal likelihood of the data under
    the process noise ``q = (q_accel, q_dipole)``, up to a constant that does
    not depend on ``q``: at the solution ``values`` (a minimum of the graph's
    error ``E``) ``log p(z | q) = -E - log det R - motion_log_det + const``,
    ``R`` the QR factor of the whitened linearisation (``log det R`` is half
    the log determinant of the information matrix).  The robust weights are
    held as they are: compare values of ``q`` with the same weights.

    Parameters
    ----------
    graph, values : the graph built with ``q`` and its solution
    times : (N,) array
        The times of the chain's samples (its motion factors join consecutive ones).
    q : (q_accel, q_dipole)
    """
    net = graph.linearize(values).eliminateSequential(function=gtsam.EliminateQR)
    # log |det R| from the conditionals' diagonals (QR leaves some negative:
    # gtsam's logDeterminant takes their log unsigned and gives nan)
    log_det = sum(float(np.sum(np.log(np.abs(np.diag(net.at(i).R()))))) for i in range(net.size()))
    return float(-graph.error(values) - log_det - motion_log_det(times, *q))


EVIDENCE_TOL = 0.1
"""A step of :func:`select_noise` must raise the log evidence by more than
this to be taken (below it the data do not tell the two values apart)."""


def select_noise(solve_at, q0: float, lo: float, hi: float, step: float = 10.0,
                 tol: float = EVIDENCE_TOL, refine: int = 0) -> tuple[float, list, object]:
    """Maximum marginal likelihood in ``log q``: from ``q0`` walk down by
    ``step`` while the evidence rises (by more than ``tol``), else up, within
    ``[lo, hi]``; then, where the best grid value has a tried neighbour on
    each side (a bracket), up to ``refine`` steps of successive parabolic
    interpolation in ``log q`` inside it.

    Parameters
    ----------
    solve_at : callable(q, warm) -> (log evidence, result)
        Solves the graph with the process-noise density ``q`` and returns
        its :func:`log_evidence` and whatever the caller keeps.  ``warm`` is
        the result of the best value accepted so far (``None`` for the
        first solve), to warm-start from: never a value the walk rejected.
    q0 : float
        Where the walk starts (the configured value, clipped into
        ``[lo, hi]``: a start outside would never step inside).
    lo, hi : float
        The grid's bounds.
    refine : int
        Parabolic steps after the walk (0: the grid value).  A step is
        solved only where the parabola through the best value and its two
        nearest tried neighbours is concave and its vertex is more than
        ``REFINE_MIN`` of a step from every value tried; it is kept if its
        evidence exceeds the best by more than ``tol``.

    Returns
    -------
    q : float
        The value of largest evidence.
    tried : list of (q, log evidence)
        Every value solved, in order.
    result : the best value's result
    """
    q0 = min(max(q0, lo), hi)
    best_e, best_r = solve_at(q0, None)
    best_q, tried = q0, [(q0, best_e)]
    for direction in (1.0 / step, step):
        q = best_q * direction
        moved = False
        while lo * (1 - 1e-9) <= q <= hi * (1 + 1e-9):
            e, r = solve_at(q, best_r)
            tried.append((q, e))
            if not e > best_e + tol:
                break
            best_q, best_e, best_r, moved = q, e, r, True
            q *= direction
        if moved:
            break
    for _ in range(refine):
        u = np.log(np.array([t for t, _ in tried]) / best_q) / np.log(step)
        ev = np.array([e for _, e in tried])
        below, above = np.flatnonzero(u < -1e-9), np.flatnonzero(u > 1e-9)
        if not below.size or not above.size:
            break                       # at a bound: no bracket
        i, j = below[np.argmax(u[below])], above[np.argmin(u[above])]
        (um, em), (up, ep) = (u[i], ev[i]), (u[j], ev[j])
        # the vertex of the parabola through (um, em), (0, best_e), (up, ep)
        a = ((em - best_e) / um - (ep - best_e) / up) / (um - up)
        b = (em - best_e) / um - a * um
        if not a < 0:
            break
        v = float(np.clip(-b / (2 * a), um / 2, up / 2))
        if np.min(np.abs(u - v)) < REFINE_MIN:
            break
        q = best_q * step ** v
        e, r = solve_at(q, best_r)
        tried.append((q, e))
        if not e > best_e + tol:
            break
        best_q, best_e, best_r = q, e, r
    return best_q, tried, best_r


REFINE_MIN = 0.05
"""The parabolic refinement of :func:`select_noise` stops where its next
value is within this fraction of a step (in ``log q``) of one tried."""


def _damped(lin: gtsam.GaussianFactorGraph, keys: list[tuple[int, int]], lam: float) -> gtsam.GaussianFactorGraph:
    d = gtsam.GaussianFactorGraph()
    d.push_back(lin)
    for key, dim in keys:
        d.add(gtsam.JacobianFactor(key, np.sqrt(lam) * np.eye(dim), np.zeros(dim), gtsam.noiseModel.Unit.Create(dim)))
    return d


def optimise(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, keys: list[tuple[int, int]],
             reweight=None, max_iterations: int = 30, progress: bool = False,
             tol: float = 1e-10) -> tuple[gtsam.Values, dict]:
    """Levenberg-Marquardt driven here: linearise, damped solve, retract.

    Parameters
    ----------
    graph : NonlinearFactorGraph
    values : Values
        Initial estimate.
    keys : list of (key, dimension)
        Every variable (for the damping).
    reweight : callable(Values) -> int, optional
        Refreshes robust weights from the current estimate after each
        accepted step; returns how many measurements it down-weighted.
    tol : float
        Stop once a step lowers the error by less than this fraction (or
        moves no variable by more than 1e-10).
    """
    lam = 1e-3
    err = graph.error(values)
    it = 0
    history = [err]
    t0 = time.perf_counter()
    bar = tqdm(total=max_iterations, desc="graph LM", disable=not progress, leave=False)
    while it < max_iterations:
        it += 1
        bar.update(1)
        lin = graph.linearize(values)
        improved = False
        for _ in range(8):
            try:
                delta = _damped(lin, keys, lam).optimize(gtsam.EliminateQR)
            except RuntimeError:        # indeterminate at this damping: damp more
                lam *= 10.0
                continue
            cand = values.retract(delta)
            e2 = graph.error(cand)
            if e2 < err:
                values, lam, improved = cand, max(lam / 10.0, 1e-9), True
                break
            lam *= 10.0
        if not improved:
            break
        rel = (err - e2) / max(err, 1e-300)
        err = e2
        history.append(err)
        if reweight is not None and reweight(values):
            err = graph.error(values)      # same factors, new weights
        step = float(np.max(np.abs(delta.vector()))) if delta.size() else 0.0
        if rel < tol or step < 1e-10:
            break
    bar.close()
    return values, {"iterations": it, "final_error": float(err), "initial_error": float(history[0]),
                    "optimise_seconds": time.perf_counter() - t0}


def batch(shot: Shot, cfg: Config, progress: bool = False, ch=None, ch_info: dict | None = None) -> Track:
    """Batch factor-graph smoothing of a whole shot, initialised from RTS
    (``ch``, ``ch_info``: the channels handed down, as for
    :func:`magfilter.estimators.trajectory.filter_shot`)."""
    gc = cfg.graph
    run, qa, qd, ch = trajectory.filter_shot(shot, cfg, progress, ch, ch_info)
    xs, ps = smoothing.rts_smooth(run, shot.time, qa, qd)
    k0 = run.k0
    init = (k0, run.x_prior[k0], run.p_prior[k0])
    first, back_gain = k0, None
    if shot.prior is None:
        # the filter's start came from these same samples (a batch solve or a
        # pointwise fit): as a prior it would count them twice, so it only
        # regularises (std x DIFFUSE_START)
        init = (k0, init[1], init[2] * DIFFUSE_START ** 2)
        # the samples between the trigger and the seed, as the RTS track has them
        xs, ps, back, binfo = trajectory.extend_backward(shot, ch, xs, ps, k0, qa, qd, cfg, run.source, gains=True)
        first = int(np.argmax(back)) if back.any() else k0
        back_gain = binfo.get("backward_gain")
    with np.errstate(invalid="ignore"):
        scale = np.sqrt(np.abs(np.einsum("nii->ni", ps)))
    scale = np.where(np.isfinite(scale) & (scale > 0), scale, state_scale(init[1])[None])
    # the graph ends where the smoothed position is no longer determined (the
    # projectile gone from the array): beyond, the system is too ill-conditioned
    pstd = np.sqrt(np.nan_to_num(np.max(np.einsum("nii->ni", ps[:, :3, :3]), axis=1), nan=np.inf))
    seen = np.flatnonzero(pstd[k0:] < gc.max_position_std) + k0
    n_total, c = shot.n_samples, len(shot.coils)
    n = int(seen[-1]) + 1 if seen.size else k0 + 1
    # ... nor beyond the last sample where some channel sees the projectile
    # (ukf_mod.STRONG noise deviations) where Channels.cut_after_signal says
    # so (the noise at its floor, or offsets from the data: rts's smoother
    # has the same rule)
    with np.errstate(invalid="ignore"):
        level = np.nan_to_num(np.nanmax(np.abs((shot.voltage - ch.offset) / ch.noise), axis=1))
    # (or, with [graph] signal_cut = "left", where the RTS track leaves the array, if later: signal_cut)
    end, cut_said = trajectory.signal_cut(shot, level, k0, xs, ps, rule=gc.signal_cut)
    n_seen, signal_end = n, None
    if ch.cut_after_signal and end is not None:
        n = min(n, end)
        # from the cut on (up to n_seen) the track is the RTS pass's (after_signal_tail)
        signal_end = n if n < n_seen else None
    # ... nor after the track comes to rest inside the target (rts's rule, [ukf] smoother_rest =
    # "cut": a magnet at rest induces only noise, whose fit moved the position and the moment and
    # the law's depth 7 std; mechanics.md session 12): the track ends REST_KEPT after the stop
    # With "hold" (the rest model) the graph's last state is held at rest (velocity and moment rate 0)
    # and the samples after it measure the offsets alone (trajectory.trajectory_smooth's rest model)
    rest_text = "all samples kept ([ukf] smoother_rest = keep)"
    rest_hold = None
    if cfg.ukf.smoother_rest in ("cut", "hold"):
        cut, rest_text = trajectory.rest_cut(shot, xs, ps, np.all(np.isfinite(xs), axis=1), "the graph",
                                             model=cfg.ukf.smoother_rest)
        if cut is not None and signal_end is not None and cut > k0 + 1 and cut <= n:
            signal_end = None            # the track ends at rest, before the tail
        elif cut is not None and signal_end is not None and cut > n:
            n_seen = min(n_seen, cut)    # the tail stops at rest (rts's after_signal)
        if cut is not None and cut > k0 + 1 and cut <= n:
            n = cut
            if cfg.ukf.smoother_rest == "hold":
                rest_hold = cut
                rest_text += (f" (in the graph: the rest pseudo-factor on its last state, sample {cut - 1}, "
                              f"not on sample {cut} as in rts; the samples from {cut} on only as the offsets' "
                              f"measurement where the offsets are variables; its track ends there)")
        elif cut is not None and cut > k0 + 1:
            rest_text = f"all samples kept (the graph ends at sample {n - 1}, before the rest cut, sample {cut})"
        elif cut is not None:
            rest_text = f"all samples kept (the rest cut, sample {cut}, is not after the graph's start {k0})"
    cal = gc.calibrate
    # auto: offset variables where the first pass (trajectory.filter_shot) found the
    # data ask for offsets no quiet pre-trigger measured
    from_data = ch.offsets_from_data
    want_off = cal in (True, "offsets") or (cal in ("auto", "test") and from_data)
    # a pre-trigger's offsets are a mean of n_pretrigger noisy samples: their
    # error (1/sqrt(n) noise deviations, the same on every sample) is as large
    # as what the whole pass averages the white noise down to, so it goes in as
    # offset variables with that prior (measured on afrl_projectile_long8 at
    # 0.1 %: taken as exact, 0.30 mm at coverage 0.59; with the true offsets
    # 0.16 mm at 1.00)
    pre_sigma = None
    if (cal in ("auto", "test") and not want_off and ch.offsets_measured and ch.offset_kind.startswith("pretrigger")
            and gc.pretrigger_offsets == "variables"):
        pre_sigma = ch.offset_prior(gc.offset_prior)[0]     # the pre-trigger's (less its far field)
        want_off = True
    if cal in ("auto", "test"):
        why = ("offsets: variables with the pre-trigger's prior (its mean of "
               f"{int(ch.n_pretrigger)} samples, +- 1/sqrt(n) noise deviations)" if pre_sigma is not None
               else "offsets: variables (no quiet pre-trigger measured them; the first pass found them)" if want_off
               else "offsets: from the pre-trigger" if ch.offsets_measured
               else "offsets: not estimated (the first pass did not raise the likelihood)")
    else:
        why = f"as configured (calibrate = {cal})"
    source, source_info = _source(shot, cfg, ch, xs[first:n, :3])
    drag_frac, drag_start, stops = None, None, False
    jerk = gc.motion == "white_jerk"
    if jerk and gc.drag_model == "poncelet":
        raise MagfilterError(shot.source, "[graph]", "motion = 'white_jerk' and drag_model = 'poncelet' "
                             "are two motion models: choose one")
    if gc.drag_model == "poncelet" or (gc.drag_model == "auto" and not jerk):
        # auto: the law wherever the shot has a target the RTS track passes
        # through; not where it stops inside (benchmarks/results/mechanics.md:
        # the law wins on every sand_poncelet cell, but on sand_stop its c2
        # and depth are less accurate than the fit of the smoothed speeds)
        drag_frac, drag_start, dinfo = _drag_setup(shot, run, xs, ps, first, n,
                                                   through_only=gc.drag_model == "auto", back_gain=back_gain)
        info_drag = {"auto_drag_model": f"{dinfo['auto_drag_model']} (drag_model = {gc.drag_model})"}
        stops = bool(dinfo.get("stops"))
    else:
        info_drag = {"auto_drag_model": "none (the constant-velocity prior everywhere; "
                                        f"drag_model = {gc.drag_model}, motion = {gc.motion})"}
    lever_window, window_edges = None, None
    if drag_frac is not None:
        # the intervals where the reference point may be inside the target:
        # the RTS track's, the planes widened by WINDOW_MARGIN
        wide = inside_fractions(xs[:, 0], np.linalg.norm(xs[:, 3:6], axis=1), shot.entry_x - WINDOW_MARGIN,
                                shot.exit_x + WINDOW_MARGIN, DRAG_MIN_SPEED) > 0.0
        wide[: max(first, 0)] = False
        wide[max(n - 1, 0):] = False
        lever_window = np.zeros(n_total, bool)
        lever_window[:wide.size] = wide
        # the window's edges: ramps WINDOW_RAMP samples' travel wide (the RTS track's at each plane)
        window_edges = lever_edges(xs[first:n, 0], shot.entry_x, shot.exit_x)
    # with the drag law in the motion model the white acceleration is only
    # what the law leaves out: [graph] drag_q_accel (0: [model] q_accel)
    qg = float(gc.drag_q_accel) if drag_frac is not None else 0.0
    qg = qg if qg > 0.0 else qa
    qnow = [qg, qd]          # the process noise the graphs are built with (select_noise may change it)

    def setup(offsets: bool, gains: bool, src: Measurement | None, start: gtsam.Values | None = None,
              weights: np.ndarray | None = None, q: tuple[float, float] | None = None, lever: bool = True,
              lever_prior: float = LEVER_PRIOR):
        """The model, graph, initial values, keys and reweighting of one
        choice of variables (from the RTS track, or from ``start``), with the
        process noise ``q`` (default: ``qnow``); ``lever``: the lever
        variable where the source is a multipole of unknown shape and the
        drag law is the motion model, with the prior std ``lever_prior``
        (scaled; :data:`LEVER_HELD`: held at 0)."""
        model = _Model(shot, ch, scale, gc.robust, gc.robust_k, offsets or gains, gains, src)
        model.model_error = float(cfg.model.model_error)
        model.offset_sigma = pre_sigma
        model.rest_hold = rest_hold
        if weights is not None:
            model.weights = weights.copy()
        values = gtsam.Values() if start is None else gtsam.Values(start)
        keys = []
        if drag_frac is not None:
            model.drag_fraction = np.zeros(n_total)
            model.drag_fraction[:drag_frac.size] = drag_frac
            if not values.exists(DRAG):
                values.insert(DRAG, drag_start / DRAG_SCALE)
            keys.append((DRAG, 2))
        if model.n_shape:
            if not values.exists(SHAPE):
                values.insert(SHAPE, np.zeros(model.n_shape))
            keys.append((SHAPE, model.n_shape))
            if lever and lever_window is not None and not jerk:
                model.lever_window, model.lever_edges = lever_window, window_edges
                model.lever_prior = lever_prior
                if not values.exists(LEVER):
                    values.insert(LEVER, np.zeros(1))
                keys.append((LEVER, 1))
        for k in range(first, n):
            if start is None:
                values.insert(X(k), xs[k] / scale[k])
            keys.append((X(k), 12))
            if jerk:
                if not values.exists(A(k)):
                    values.insert(A(k), np.zeros(3))
                keys.append((A(k), 3))
        if model.calibrate:
            if not values.exists(OFFSET):
                values.insert(OFFSET, np.zeros(c))
            keys.append((OFFSET, c))
        if model.gains:
            if not values.exists(GAIN):
                values.insert(GAIN, np.ones(c))
            keys.append((GAIN, c))
        graph = build_graph(shot, model, init, tuple(qnow) if q is None else q, cfg, n, first)

        def reweight(v: gtsam.Values) -> int:
            st = {k: v.atVector(X(k)) for k in range(first, n)}
            return model.reweight(st, v.atVector(OFFSET) if model.calibrate else None,
                                  v.atVector(GAIN) if model.gains else None,
                                  v.atVector(SHAPE) if model.n_shape else None)

        return model, graph, values, keys, reweight

    def solve(offsets: bool, gains: bool, src: Measurement | None):
        model, graph, values, keys, reweight = setup(offsets, gains, src)
        reweight(values)          # robust weights at the RTS solution
        values, info = optimise(graph, values, keys, reweight, int(gc.max_iterations), progress)
        return model, graph, values, keys, reweight, info

    model, graph, values, keys, reweight, info = solve(want_off, cal is True, source)
    if cal == "test":
        # likelihood-ratio test for the gains, against the fit without them
        alt = solve(True, True, source)
        used = int(model.mask.any(axis=0).sum())
        from scipy.stats import chi2 as _chi2
        lr = 2.0 * (info["final_error"] - alt[-1]["final_error"])
        if lr > _chi2.ppf(0.999, max(used, 1)):
            model, graph, values, keys, reweight, info = alt
            why += f"; gains: variables (likelihood ratio {lr:.3g} > chi2_{used} 99.9 %)"
        else:
            why += f"; gains: not calibrated (likelihood ratio {lr:.3g} <= chi2_{used} 99.9 %)"
        info["auto_gain_lr"] = float(lr)
    if cfg.model.source == "auto" and shot.magnet is None:
        # does the shot need more than a dipole? the score test of the multipole
        msource, _ = _source(shot, cfg, ch, xs[first:n, :3], "multipole")
        # (the test without the lever: the dipole's graph has none)
        mmodel, mgraph, mvalues, mkeys, mreweight = setup(model.calibrate, model.gains, msource, values,
                                                          model.weights, lever=False)
        choice, test = score_test(mgraph, mvalues)
        keep, test = _null_test(test, mmodel.n_shape, lambda: score_null(
            model, graph, values, keys, reweight, mmodel, mgraph, first, n, int(gc.max_iterations)))
        if keep:
            kept = {k: v for k, v in info.items() if k.startswith("auto_")}
            dipole = (model, graph, values, keys, reweight, info, source_info)
            mmodel, mgraph, mvalues, mkeys, mreweight = setup(model.calibrate, model.gains, msource, mvalues,
                                                              model.weights)
            mvalues, minfo = optimise(mgraph, mvalues, mkeys, mreweight, int(gc.max_iterations), progress)
            # the null decides; the Bayes factor and c3 at the two solutions (trajectory.multipole_earns_place,
            # rts's rule) are recorded beside it; only a c3 below what fits through the gun's bore
            # (physics.c3_floor) still keeps the dipole; the graph's error is half the cost
            drop = 2.0 * (info["final_error"] - minfo["final_error"])
            try:
                scov = marginal(mgraph.linearize(mvalues).eliminateMultifrontal(function=gtsam.EliminateQR), SHAPE)
            except RuntimeError:
                scov = np.full((mmodel.n_shape, mmodel.n_shape), np.nan)
            lead = float(mvalues.atVector(SHAPE)[0] / np.sqrt(scov[0, 0])) if scov[0, 0] > 0 else 0.0
            floor = trajectory.c3_floor_z(float(mvalues.atVector(SHAPE)[0] * SHAPE_SCALE[0]),
                                          float(np.sqrt(max(scov[0, 0], 0.0)) * SHAPE_SCALE[0]))
            _, log_bf, occam, limit = trajectory.multipole_earns_place(drop, scov, SHAPE_PRIOR, lead, floor_z=floor)
            test.update(auto_source_cost_drop=drop, auto_source_log_bayes_factor=log_bf, auto_source_occam=occam,
                        auto_source_drop_limit=limit, auto_source_c3_z=lead, auto_source_c3_floor_z=floor)
            if floor < -trajectory.SHAPE_LEAD_DEVIATIONS:
                keep = False
                test["auto_source_model"] = trajectory.dipole_kept(
                    test["auto_source_score"], test["auto_source_null_threshold"],
                    "at its solution " + trajectory.below_floor(floor))
                model, graph, values, keys, reweight, info, source_info = dipole
            else:
                model, graph, values, keys, reweight = mmodel, mgraph, mvalues, mkeys, mreweight
                source_info = {"source_model": "multipole",
                               **{k: v for k, v in source_info.items() if k != "source_model"}}
                dip_iterations = info["iterations"]
                info = minfo
                info.update(kept, dipole_iterations=dip_iterations)
        info.update(test)
    if not jerk:
        model, graph, values, keys, reweight, info = _choose_noise(
            shot, cfg, setup, (model, graph, values, keys, reweight, info), qnow, first, n,
            drag_frac is not None, qa, stops)
    else:
        # the walks' evidence and their starting points are the white-acceleration
        # model's: with white jerk both values stay as configured, and the track says so
        info["auto_q_dipole"] = (f"{qnow[1]:.3g} A^2 m^4/s^3 (as configured: q_dipole_select = "
                                 f"{gc.q_dipole_select} is not applied with motion = white_jerk)")
        info["auto_drag_q_accel"] = (f"not used (motion = white_jerk has no drag law; drag_q_select = "
                                     f"{gc.drag_q_select} is not applied)")
        if gc.q_accel_select != "fixed":
            info["auto_q_accel"] = (f"not used (motion = white_jerk; q_accel_select = {gc.q_accel_select} "
                                    "is not applied)")
    if source_info["source_model"] == "cylinder" and not jerk:
        # configure from the data, and say so: do the data contradict the given cylinder?
        alt, check = _given_size_check(shot, cfg, ch, setup, (model, graph, values, keys, reweight, info),
                                       xs[first:n, :3])
        info.update(check)
        if alt is not None:
            # auto: the multipole of unknown shape, its noise chosen as on any multipole shot
            model, graph, values, keys, reweight, info = _choose_noise(
                shot, cfg, setup, alt, qnow, first, n, drag_frac is not None, qa, stops)
            info.update(check)
            source_info = {**source_info, "source_model": "multipole"}
    elimination = None       # the final graph's (linearisation, QR elimination), where the lever's test kept
                             # the solution it eliminated
    if model.lever_window is not None and gc.lever == "test":
        # is the lever worth its place? (else held at 0: lever_earns_place)
        (model, graph, values, keys, reweight, info), said, elimination = _lever_choice(
            setup, (model, graph, values, keys, reweight, info), tuple(qnow), int(gc.max_iterations), progress)
        info.update(said)
    elif model.lever_window is not None and gc.lever == "shape":
        # the lever's prior from the body's fore-aft asymmetry (lever_shape_prior)
        (model, graph, values, keys, reweight, info), said, elimination = _lever_shape_choice(
            setup, (model, graph, values, keys, reweight, info), tuple(qnow), int(gc.max_iterations), progress)
        info.update(said)
    elif model.lever_window is not None:
        info["auto_lever"] = "estimated (lever = estimated)"
    info["auto_calibration"] = why
    info["auto_smoother_rest"] = rest_text
    info["auto_model_error"] = float(cfg.model.model_error)
    info.update(info_drag)
    t0 = time.perf_counter()
    if drag_frac is not None and gc.drag_c0_bound == "hinge":
        # c0 >= 0 (the one-sided factor): a solution resting below the bound
        # (by C0_BOUND_SIGMA^2 times the data's pull) is put on it, where the
        # factor is flat, so that c0's marginal std is the data's curvature at
        # the bound, not the factor's width
        dv = values.atVector(DRAG)
        if dv[0] < 0.0:
            values = gtsam.Values(values)
            values.update(DRAG, np.array([0.0, dv[1]]))
            elimination = None
            info["auto_drag_c0_bound"] = (f"c0 at its bound (0): the solve rested at {dv[0] * DRAG_SCALE[0]:.3g} "
                                          "m/s^2 under the one-sided factor, put on the bound; its std is the "
                                          "data's curvature there ([graph] drag_c0_bound = hinge)")
        else:
            info["auto_drag_c0_bound"] = "c0 inside the bound ([graph] drag_c0_bound = hinge): the factor is flat"
    # marginals from a QR elimination of the final linearisation: gtsam.Marginals
    # eliminates by Cholesky, which fails ("indeterminate") on long shots
    if elimination is not None:
        lin, marg = elimination
    else:
        lin = graph.linearize(values)
        marg = lin.eliminateMultifrontal(function=gtsam.EliminateQR)
    state = np.full((n_total, 12), np.nan)
    cov = np.full((n_total, 12, 12), np.nan)
    for k in range(first, n):
        state[k] = values.atVector(X(k)) * scale[k]
        cov[k] = marginal(marg, X(k)) * np.outer(scale[k], scale[k])
    acc = None
    if jerk:
        acc = (np.full((n_total, 3), np.nan), np.full((n_total, 3), np.nan))
        for k in range(first, n):
            acc[0][k] = values.atVector(A(k)) * ACC_SCALE
            # the marginal by QR (the Bayes tree's default Cholesky finds the
            # acceleration's marginal factor indeterminate)
            acc[1][k] = np.sqrt(np.maximum(np.diag(marginal_qr(marg, A(k))), 0.0)) * ACC_SCALE
        info["q_jerk"] = float(gc.q_jerk)
    info["marginals_seconds"] = time.perf_counter() - t0
    qa_used = np.asarray(qnow[0], float)
    if qa_used.ndim:
        # one density per axis: the track's q_accel is their geometric mean, q_accel_axes the three
        info["q_accel_axes"] = qa_used.copy()
    qa_track = float(np.exp(np.mean(np.log(qa_used)))) if qa_used.ndim else float(qa_used)
    info.update({"q_accel": qa_track, "q_dipole": qnow[1], "robust": gc.robust,
                 "downweighted_measurements": int((model.weights < 0.99).sum())})
    info.update({k: v for k, v in run.info.items() if k.startswith("auto_") and k not in info})
    if model.calibrate:
        info["offset_estimate_V"] = values.atVector(OFFSET) * ch.noise
        try:
            info["offset_std_V"] = np.sqrt(np.diag(marginal(marg, OFFSET))) * ch.noise
        except RuntimeError:
            info["offset_std_V"] = np.full(c, np.nan)
    if model.gains:
        info["gain_estimate"] = values.atVector(GAIN)
        try:
            info["gain_std"] = np.sqrt(np.diag(marginal(marg, GAIN)))
        except RuntimeError:
            info["gain_std"] = np.full(c, np.nan)
    info.update(source_info)
    if model.n_shape:
        c_est = values.atVector(SHAPE) * SHAPE_SCALE
        c_std = np.sqrt(np.diag(marginal(marg, SHAPE))) * SHAPE_SCALE
        for i, order in enumerate(SHAPE_ORDERS):
            info[f"shape_c{order}"], info[f"shape_c{order}_std"] = float(c_est[i]), float(c_std[i])
    if model.lever_window is not None:
        info["lever_offset_m"] = float(values.atVector(LEVER)[0]) * LEVER_SCALE
        info["lever_offset_std_m"] = float(np.sqrt(marginal(marg, LEVER)[0, 0])) * LEVER_SCALE
    valid = np.zeros(n_total, bool)
    valid[first:n] = True
    stop, info["auto_graph_after_signal"] = after_signal_tail(state, cov, xs, ps, None if jerk else signal_end,
                                                              n_seen)
    if jerk and signal_end is not None:
        info["auto_graph_after_signal"] = (f"none: the track ends at sample {n - 1} (the last strong one); the RTS "
                                           "pass's tail is not joined to the white-jerk model's chain")
    if ch.cut_after_signal:
        info["auto_graph_after_signal"] += f" ({cut_said})"
    valid[n:stop] = True
    info["graph_samples"] = n - first
    info["backward_samples"] = k0 - first
    tr = make_track(shot, "graph", state, cov, valid, info, ch)
    from ..mechanics import attach, graph_chain

    if jerk:
        # the chain's samples are the state and its acceleration, [x_k, a_k]
        scale15 = np.c_[scale, np.full((n_total, 3), ACC_SCALE)]
        chain = graph_chain(lin, X, first, n, scale15, shot.time, np.c_[tr.state, acc[0]], dict(keys), aux_of=A)
    else:
        chain = graph_chain(lin, X, first, n, scale, shot.time, tr.state, dict(keys))
    if stop > n:
        chain = chain_with_tail(chain, run, shot.time, xs, ps, n, stop)
    # (the chain carries the shot-wide variables' part: its marginals are the
    # graph's own, and its cross-covariances are consistent with them)
    acc_note, law_seconds = None, 0.0
    if drag_frac is not None:
        # inside the target the acceleration is the law's at each sample's
        # velocity, with the delta-method std of the joint marginal of that
        # velocity and (c0, c2): the chain is conditional on the drag variable,
        # and with the small white acceleration the likelihood leaves beside the
        # law its differentiated velocities would be as sure as (c0, c2) were known
        t0 = time.perf_counter()
        acc = _law_acceleration(lin, keys, chain, tr.state, tr.covariance, tr.valid, shot, scale,
                                values.atVector(DRAG) * DRAG_SCALE)
        acc_note = (f"inside the target: the drag law at the graph's velocity, std from the joint marginal of "
                    f"the velocity and (c0, c2) ({int(np.isfinite(acc[2]).sum())} samples); outside it"
                    + (f", and after the signal's cut (samples {n} to {stop - 1}: the RTS pass's track),"
                       if stop > n else "")
                    + " the chain's differentiated velocities (ICI rule)")
        acc = acc[:2]
        law_seconds = time.perf_counter() - t0
    tr = attach(tr, shot, chain, acc, acc_note)
    if drag_frac is not None:
        tr.info["law_acceleration_seconds"] = law_seconds
        c_est = values.atVector(DRAG) * DRAG_SCALE
        c_cov = marginal(marg, DRAG) * np.outer(DRAG_SCALE, DRAG_SCALE)
        tr.info["drag_c0"], tr.info["drag_c2"] = float(c_est[0]), float(c_est[1])
        if tr.mechanics:
            # the law is the graph's own motion model: its parameters and their
            # marginal covariance replace the fit of the smoothed speeds
            sd = np.sqrt(np.maximum(np.diag(c_cov), 0.0))
            tr.info["auto_mechanics"] = ("c0, c2: the graph's drag-law variable (its motion model inside the "
                                         "target) with its marginal covariance; entry speed: the graph's own at "
                                         "the last sample in the air")
            # fit_status: the graph's law, not the chain's fit of its speeds (which may be refused)
            status = (GRAPH_LAW_AT_BOUND_STATUS if gc.drag_c0_bound == "hinge" and c_est[0] == 0.0
                      else GRAPH_LAW_STATUS)
            tr.mechanics.update({"model": "poncelet", "fit_status": status, "c0": float(c_est[0]),
                                 "c0_std": float(sd[0]), "c2": float(c_est[1]), "c2_std": float(sd[1]),
                                 "c0_c2_corr": float(c_cov[0, 1] / max(sd[0] * sd[1], 1e-300)),
                                 # the entry speed: the graph's own at the last sample before the
                                 # entry (its full marginal), not a fit of its speeds
                                 "entry_speed": tr.mechanics["entry_speed_track"],
                                 "entry_speed_std": tr.mechanics["entry_speed_track_std"]})
            if tr.mechanics.get("stopped_inside"):
                tr.mechanics["penetration_depth"], tr.mechanics["penetration_depth_std"] = _law_depth(
                    marg, chain, tr.valid, shot.entry_x, scale, c_est)
    return tr


def after_signal_tail(state: np.ndarray, cov: np.ndarray, xs: np.ndarray, ps: np.ndarray, end: int | None,
                      stop: int) -> tuple[int, str]:
    """The graph's track after the last sample where some channel sees the
    projectile strongly (``trajectory.STRONG`` noise deviations), where
    :attr:`Channels.cut_after_signal <magfilter.preprocess.Channels.cut_after_signal>`
    ends the graph there (offsets from the data, or the noise at its floor):
    from ``end`` to ``stop`` (where the RTS position std exceeds ``[graph]
    max_position_std``, or the rest cut) the track is the RTS pass's the
    graph starts from (``xs``, ``ps``), which took those samples with the
    first pass's offsets, whose error its measurement noise carries: rts's
    own treatment (:func:`magfilter.estimators.trajectory.after_signal`).  Before,
    those samples were invalid (sand_target late 1 %: the last strong sample
    inside the array, the valid fraction 0.63-0.70 and no exit event).

    Parameters
    ----------
    state, cov : (N, 12), (N, 12, 12) arrays
        The graph's track, filled in place from ``end`` to ``stop``.
    xs, ps : (N, 12), (N, 12, 12) arrays
        The RTS pass's track.
    end : int or None
        The graph's end at the signal's cut (None: no cut, or one at rest).
    stop : int
        The sample after the tail's last.

    Returns
    -------
    stop : int
        The tail's end (``end`` itself where the RTS track is not finite
        there; 0 where there is no tail).
    said : str
        The ``auto_graph_after_signal`` text.
    """
    if end is None:
        return 0, "the graph's (no cut after the signal inside the samples the RTS track determines)"
    fin = np.all(np.isfinite(xs[end:stop]), axis=1) & np.all(np.isfinite(ps[end:stop]), axis=(1, 2))
    stop = end + (int(np.argmin(fin)) if not fin.all() else fin.size)
    state[end:stop], cov[end:stop] = xs[end:stop], ps[end:stop]
    return stop, (f"the RTS pass's from sample {end} to {stop} (the graph ends at the cut after the signal, "
                  "[graph] signal_cut: offsets from the data)")


def chain_with_tail(chain, run, times: np.ndarray, xs: np.ndarray, ps: np.ndarray, end: int, stop: int):
    """The graph's chain (samples before ``end``) continued by the RTS pass's
    from ``end`` to ``stop`` (:func:`after_signal_tail`): its marginals
    and RTS gains there (:func:`magfilter.mechanics.rts_chain`), joined
    independently at the cut (:func:`magfilter.mechanics.with_tail`), so
    that the mechanics see the track's exit."""
    from .. import mechanics as mech

    return mech.with_tail(chain, mech.rts_chain(run, times, xs, ps), end, stop)


GRAPH_LAW_STATUS = "ok (the graph's drag-law variable)"
"""The ``/mechanics`` ``fit_status`` where the graph writes its own drag law
(its drag variable and marginal covariance), whatever the fit of its chain's
smoothed speeds said."""


GRAPH_LAW_AT_BOUND_STATUS = "ok (the graph's drag-law variable; c0 at its bound (0))"
""":data:`GRAPH_LAW_STATUS` where ``[graph] drag_c0_bound = "hinge"`` put c0
on its bound."""

DRAG_Q_LOW = 1.0
"""Lowest white acceleration (m^2/s^3) the likelihood may leave with the drag
law (the grid's top is ``[model] q_accel``)."""
Q_DIPOLE_RANGE = (Q_DIPOLE_POINT_FLOOR, 1e14)
"""The grid's bounds for the moment's process noise (A^2 m^4/s^3).  The floor
is measured: on straight_yaw (a 5 deg, 400 Hz yaw) at 1 % noise the
likelihood prefers 1e7 by 12 log units over 1e8, and 1e7 gives 1.98 mm at
95 % coverage 0.41 against 1.35 mm at 0.95 (1e10: 1.38 mm at 0.98): a white
moment acceleration is no model of a periodic yaw, and where the data are
weak the evidence then takes the moment for steadier than it is
(benchmarks/results/graph_noise.md)."""
Q_DIPOLE_BODY_RANGE = (1e6, 1e14)
"""The grid's bounds where the source is a finite body (multipole or
cylinder): the evidence's maximum can lie below ``Q_DIPOLE_RANGE``'s floor
(afrl_projectile at 0.1 %, benchmarks/results/finite_magnet.md)."""
Q_ACCEL_RANGE = (1e1, 1e9)
"""The grid's bounds for the white acceleration (m^2/s^3) where ``[graph]
q_accel_select`` walks it without the drag law."""
Q_ACCEL_REFINE = 2
"""Parabolic steps in ``log q`` after the decade walk of the white
acceleration."""
Q_DIPOLE_REFINE = 2
"""Parabolic steps in ``log q`` after the decade walk of the moment's noise
(:func:`select_noise`)."""
WALK_ITERATIONS, WALK_TOL = 3, 1e-7
"""Levenberg-Marquardt iterations at most, and relative tolerance, of each
graph the walk solves (warm-started from the previous one)."""


def _lever_marginal(graph, values, keys: tuple = ()) -> tuple | None:
    """``graph``'s linearisation at ``values``, its QR elimination, the
    lever's marginal variance (m^2) and the marginal covariances of
    ``keys`` (a list, in the variables' scaled units): what
    :func:`_lever_choice` and :func:`_lever_shape_choice` start from; None
    where gtsam cannot form them (a RuntimeError)."""
    try:
        lin = graph.linearize(values)
        elimination = lin.eliminateMultifrontal(function=gtsam.EliminateQR)
        var = float(marginal(elimination, LEVER)[0, 0]) * LEVER_SCALE ** 2
        extra = [marginal(elimination, k) for k in keys]
    except RuntimeError:
        return None
    return lin, elimination, var, extra


def _lever_choice(setup, current: tuple, q: tuple, max_iterations: int, progress: bool = False
                  ) -> tuple[tuple, dict, tuple | None]:
    """The lever estimated or held at 0 (:func:`lever_earns_place`): the
    solution ``current`` (model, graph, values, keys, reweight, info; with
    the lever) against one re-solved from it with ``d`` held at 0
    (:data:`LEVER_HELD`), the same process noise ``q`` and robust weights.
    Returns the solution kept, what the track says (``auto_lever``,
    ``lever_log_bayes_factor``, the estimated ``lever_free_offset_m`` and
    its std) and ``current``'s linearisation and its QR elimination where
    ``current`` is kept (None where it is not, or its marginal could not be
    formed), so that ``batch``'s marginals reuse them rather than eliminate
    the same graph again."""
    model, graph, values = current[:3]
    d = float(values.atVector(LEVER)[0]) * LEVER_SCALE
    got = _lever_marginal(graph, values)
    if got is None:
        return current, {"auto_lever": f"estimated, {d * 1e3:.2f} mm (its marginal could not be formed: "
                                       "not tested against 0)"}, None
    lin, elimination, var, _ = got
    start = gtsam.Values(values)
    start.update(LEVER, np.zeros(1))
    m, g, v, kk, rw = setup(model.calibrate, model.gains, model.source, start, model.weights, q,
                            lever_prior=LEVER_HELD)
    v, inf = optimise(g, v, kk, None, max_iterations, progress)
    drop = 2.0 * (g.error(v) - graph.error(values))
    keep, two_log_b = lever_earns_place(drop, var)
    said = {"lever_log_bayes_factor": 0.5 * two_log_b, "lever_free_offset_m": d,
            "lever_free_offset_std_m": float(np.sqrt(var))}
    what = (f"{d * 1e3:.2f} +- {np.sqrt(var) * 1e3:.2f} mm (with it the cost falls by {drop:.3g}; "
            f"2 ln B = {two_log_b:.3g} against d = 0, its prior {LEVER_PRIOR * LEVER_SCALE:g} m)")
    if keep:
        said["auto_lever"] = f"estimated: {what}"
        return current, said, (lin, elimination)
    said["auto_lever"] = f"held at 0 (the magnetic centre is the drag law's point): estimated it was {what}"
    info = dict(current[5])
    info.update(final_error=inf["final_error"], lever_held_iterations=inf["iterations"])
    return (m, g, v, kk, rw, info), said, None


def _lever_shape_choice(setup, current: tuple, q: tuple, max_iterations: int, progress: bool = False
                        ) -> tuple[tuple, dict, tuple | None]:
    """The lever under the prior :func:`lever_shape_prior` of the solution
    ``current`` (model, graph, values, keys, reweight, info; with the lever
    under :data:`LEVER_PRIOR`): its ``c_3``, ``c_4`` and ``c_4``'s std; the
    solution is re-solved from itself under that prior (the same process
    noise ``q`` and robust weights) where the prior is narrower than
    :data:`LEVER_PRIOR`.  Returns the solution kept, what the track says
    (``auto_lever``, ``lever_prior_m``, the estimate under the wide prior
    ``lever_free_offset_m`` and its std) and ``current``'s linearisation and
    its QR elimination where ``current`` is kept (else None)."""
    model, graph, values = current[:3]
    d = float(values.atVector(LEVER)[0]) * LEVER_SCALE
    got = _lever_marginal(graph, values, (SHAPE,))
    if got is None:
        return current, {"auto_lever": f"estimated, {d * 1e3:.2f} mm (its marginals could not be formed: "
                                       "no prior from the shape)"}, None
    lin, elimination, var, (scov,) = got
    c = values.atVector(SHAPE) * SHAPE_SCALE
    c4_std = float(np.sqrt(max(scov[1, 1], 0.0))) * SHAPE_SCALE[1]
    prior = lever_shape_prior(float(c[0]), float(c[1]), c4_std)
    said = {"lever_prior_m": prior, "lever_free_offset_m": d, "lever_free_offset_std_m": float(np.sqrt(var))}
    what = (f"the shape's prior {prior * 1e3:.3g} mm (c3 {c[0] * 1e6:.4g} mm^2, c4 {c[1] * 1e9:.4g} +- "
            f"{c4_std * 1e9:.3g} mm^3); under the wide prior {d * 1e3:.2f} +- {np.sqrt(var) * 1e3:.2f} mm")
    if prior >= LEVER_PRIOR * LEVER_SCALE:
        said["auto_lever"] = f"estimated: {what}"
        return current, said, (lin, elimination)
    m, g, v, kk, rw = setup(model.calibrate, model.gains, model.source, gtsam.Values(values), model.weights, q,
                            lever_prior=prior / LEVER_SCALE)
    v, inf = optimise(g, v, kk, None, max_iterations, progress)
    said["auto_lever"] = f"{float(v.atVector(LEVER)[0]) * LEVER_SCALE * 1e3:.2f} mm under {what}"
    info = dict(current[5])
    info.update(final_error=inf["final_error"], lever_shape_iterations=inf["iterations"])
    return (m, g, v, kk, rw, info), said, None


def _choose_noise(shot: Shot, cfg: Config, setup, current: tuple, qnow: list, first: int, n: int,
                  drag: bool, q_top: float, stops: bool = False) -> tuple:
    """``[graph] drag_q_select`` and ``q_dipole_select`` = "likelihood": the
    white acceleration left with the drag law (where the law is the motion
    model) and then the moment's process noise, each by maximum marginal
    likelihood (:func:`select_noise`, decades from the configured value; the
    moment's then refined in log q, ``Q_DIPOLE_REFINE``), every graph
    re-solved from the best solution accepted so far with the robust weights
    held.  Updates ``qnow`` and ``info`` (``auto_drag_q_accel``,
    ``auto_q_dipole``: the value, what was tried and each log evidence
    relative to the chosen; ``drag_q_accel_tried``, ``q_dipole_tried`` and
    their ``_log_evidence``: the same as arrays); returns the chosen solution
    as ``current``.  ``stops``: the RTS track comes to rest inside the
    target (the moment's noise is then chosen too, see below).

    ``[graph] q_accel_select`` (default fixed) walks the white acceleration
    the same way after the drag law's: one value (likelihood, free flight
    only: with the law drag_q_select's walk is that already) within
    ``Q_ACCEL_RANGE``, or one per axis x, y, z (axis, one walk after the
    other, the law's range with the law), each refined by
    ``Q_ACCEL_REFINE`` parabolic steps; ``auto_q_accel`` and ``auto_q`` say
    what was chosen, ``q_accel_tried_x`` etc. what was tried.  A value whose
    graph cannot be solved is never chosen."""
    gc = cfg.graph
    model = current[0]
    kept = dict(current[5])
    times = shot.time[first:n]
    notes = {}

    def with_q(which: int, axis: int | None, q: float) -> list:
        qq = list(qnow)
        if axis is None:
            qq[which] = q
        else:
            per_axis = np.broadcast_to(np.asarray(qq[0], float), (3,)).copy()
            per_axis[axis] = q
            qq[0] = per_axis
        return qq

    def walk(which: int, lo: float, hi: float, what: str, unit: str, refine: int = 0, axis: int | None = None):
        nonlocal current

        def solve_at(q: float, warm: tuple | None):
            qq = with_q(which, axis, q)
            # warm-started from the best solution accepted so far (the walk's
            # start: the solution handed in), never from a rejected value
            start = (current if warm is None else warm)[2]
            m, g, v, kk, rw = setup(model.calibrate, model.gains, model.source, start, model.weights, tuple(qq))
            # weights held, to the evidence's accuracy (not the final solve's)
            try:
                v, inf = optimise(g, v, kk, None, min(int(gc.max_iterations), WALK_ITERATIONS), False, WALK_TOL)
                e = log_evidence(g, v, times, tuple(qq))
            except (RuntimeError, ValueError):
                # a graph that cannot be solved or whose evidence is not
                # defined at this q is never chosen
                return -np.inf, None
            return e, (m, g, v, kk, rw, inf)

        q0 = qnow[which] if axis is None else float(np.broadcast_to(np.asarray(qnow[0], float), (3,))[axis])
        q, tried, best = select_noise(solve_at, q0, lo, hi, refine=refine)
        e_best = dict(tried)[q]
        if best is None:            # no value could be solved: the start kept
            q, e_best = q0, e_best if np.isfinite(e_best) else 0.0
        else:
            qnow[:] = with_q(which, axis, q)
            current = best
        rows = ", ".join(f"{t:.2g}: {e - e_best:+.1f}" for t, e in sorted(tried))
        steps = (f", then up to {refine} parabolic steps in log q" if refine else "")
        notes[what] = (f"{q:.3g} {unit} (maximum marginal likelihood, decades from the configured "
                       f"{tried[0][0]:.3g} within [{lo:.3g}, {hi:.3g}]{steps}; log evidence against the "
                       f"chosen: {rows})" if best is not None else
                       f"{q:.3g} {unit} (as configured: no value tried within [{lo:.3g}, {hi:.3g}] could be "
                       f"solved: {', '.join(f'{t:.2g}' for t, _ in sorted(tried))})")
        bare = what[len("auto_"):]
        notes[bare + "_tried"] = np.array([t for t, _ in tried])
        notes[bare + "_log_evidence"] = np.array([e - e_best for _, e in tried])

    if drag and gc.drag_q_select == "likelihood" and qnow[0] > 0 and qnow[1] > 0:
        walk(0, DRAG_Q_LOW, max(q_top, qnow[0]), "auto_drag_q_accel", "m^2/s^3")
    elif drag:
        notes["auto_drag_q_accel"] = f"{qnow[0]:.3g} m^2/s^3 (as configured: drag_q_select = {gc.drag_q_select})"
    # the white acceleration from the data (opt-in, benchmarks/results/band_width.md session 10): one value
    # (likelihood; with the drag law drag_q_select's walk is that already) or one per axis (axis)
    qsel = gc.q_accel_select
    lo, hi = (DRAG_Q_LOW, max(q_top, qnow[0])) if drag else Q_ACCEL_RANGE
    if qsel == "likelihood" and not drag and qnow[0] > 0 and qnow[1] > 0:
        walk(0, lo, hi, "auto_q_accel", "m^2/s^3", refine=Q_ACCEL_REFINE)
    elif qsel == "axis" and qnow[0] > 0 and qnow[1] > 0:
        axes = []
        for axis in range(3):
            walk(0, lo, hi, "auto_q_accel", "m^2/s^3", refine=Q_ACCEL_REFINE, axis=axis)
            axes.append(f"{'xyz'[axis]}: {notes['auto_q_accel']}")
            for key in ("q_accel_tried", "q_accel_log_evidence"):
                notes[f"{key}_{'xyz'[axis]}"] = notes.pop(key)
        notes["auto_q_accel"] = "per axis, one walk after the other; " + "; ".join(axes)
    if qsel != "fixed" and "auto_q_accel" not in notes:
        notes["auto_q_accel"] = (f"{qnow[0]:.3g} m^2/s^3 (q_accel_select = {qsel} not applied: "
                                 + ("drag_q_select's walk chose it)" if drag else "no positive q)"))
    if qsel != "fixed":
        qa_now = np.atleast_1d(np.asarray(qnow[0], float))
        notes["auto_q_accel"] += f" (q_accel_select = {qsel})"
        notes["auto_q"] = (f"q_accel {', '.join(f'{v:.3g}' for v in qa_now)} m^2/s^3"
                           + (" (x, y, z)" if qa_now.size == 3 else "")
                           + f", q_dipole {qnow[1]:.3g} A^2 m^4/s^3: the graph's white acceleration by maximum "
                             f"marginal likelihood ([graph] q_accel_select = {qsel}); see auto_q_accel")
    # auto: the moment's noise from the data where the source is a finite body
    # (multipole or cylinder: a loose moment soaks up the body's field the
    # model leaves out, finite_magnet.md) or where the drag law is the motion
    # model (sand_poncelet's c2, mechanics.md), or where the track comes to
    # rest inside the target (near rest the voltages fix only the product of
    # moment and speed, and a loose moment trades its magnitude for the speed:
    # on sand_stop at 1e10 |m| +1.7 % and the speed -1.5 % before the stop,
    # c0 +0.2 % and the depth -0.36 mm, mechanics.md); as configured on a
    # point dipole in free flight (there the likelihood takes the moment for
    # steadier than it is at 1 % noise: tumbling's attitude 0.44 -> 0.57 deg,
    # straight_yaw's 0.32 -> 0.35 deg; graph_noise.md)
    body = model.source is not None and model.source.model != "dipole"
    want_qd = gc.q_dipole_select == "likelihood" or (gc.q_dipole_select == "auto" and (body or drag or stops))
    if want_qd and np.all(np.asarray(qnow[0]) > 0) and qnow[1] > 0:
        walk(1, *(Q_DIPOLE_BODY_RANGE if body else Q_DIPOLE_RANGE), "auto_q_dipole", "A^2 m^4/s^3",
             refine=Q_DIPOLE_REFINE)
        notes["auto_q_dipole"] += f" (q_dipole_select = {gc.q_dipole_select})"
    else:
        why = ("a point dipole without the drag law, not stopping inside the target" if gc.q_dipole_select == "auto"
               else "as configured")
        notes["auto_q_dipole"] = (f"{qnow[1]:.3g} A^2 m^4/s^3 ({why}: q_dipole_select = {gc.q_dipole_select})")
    m, g, v, kk, rw, inf = current
    if any(key.endswith("_tried") or "_tried_" in key for key in notes):
        # the chosen graph solved to the end, with the robust reweighting
        v, inf = optimise(g, v, kk, rw, int(gc.max_iterations), False)
    return m, g, v, kk, rw, {**kept, **inf, **notes}


def covariance_columns(lin: gtsam.GaussianFactorGraph, key: int, dim: int,
                       keys: list[tuple[int, int]]) -> dict[int, np.ndarray]:
    """The columns of the covariance (the inverse information) that belong to
    ``key``: for every variable its cross-covariance with ``key``, (its
    dimension, ``dim``) in the variables' own (scaled) units, by two
    triangular solves per column with the QR factor of ``lin`` (a full
    covariance column, not one joint marginal per variable).

    Parameters
    ----------
    lin : the linearised graph
    key, dim : the variable and its dimension
    keys : list of (key, dimension)
        Every variable of ``lin``.
    """
    net = lin.eliminateSequential(function=gtsam.EliminateQR)
    cols = []
    for j in range(dim):
        e = gtsam.VectorValues()
        for kk, d in keys:
            v = np.zeros(d)
            if kk == key:
                v[j] = 1.0
            e.insert(kk, v)
        cols.append(net.backSubstitute(net.backSubstituteTranspose(e)))
    return {kk: np.column_stack([np.asarray(col.at(kk)) for col in cols]) for kk, _ in keys}


def _law_acceleration(lin: gtsam.GaussianFactorGraph, keys: list[tuple[int, int]], chain, state: np.ndarray,
                      cov: np.ndarray, valid: np.ndarray, shot: Shot, scale: np.ndarray,
                      c: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The acceleration (N, 3) and its std: inside the target (the graph's
    position between the planes, faster than ``DRAG_MIN_SPEED``) Poncelet's
    law at the sample's velocity and ``c = (c0, c2)``, its std by the delta
    method from their joint covariance (each sample's marginal ``cov``, and
    its cross-covariance with the drag variable, :func:`covariance_columns`);
    elsewhere the chain's differentiated velocities
    (:func:`magfilter.mechanics.acceleration`).  The third array is 1 where
    the law was used, nan elsewhere."""
    from .. import mechanics as mech

    a, s, _ = mech.acceleration(chain, valid, (shot.entry_x, shot.exit_x))
    used = np.full(shot.n_samples, np.nan)
    speed = np.linalg.norm(np.nan_to_num(state[:, 3:6]), axis=1)
    inside = valid & (state[:, 0] > shot.entry_x) & (state[:, 0] < shot.exit_x) & (speed > DRAG_MIN_SPEED)
    if not inside.any():
        return a, s, used
    cols = covariance_columns(lin, DRAG, 2, keys)
    c_cov = cols[DRAG] * np.outer(DRAG_SCALE, DRAG_SCALE)
    for k in np.flatnonzero(inside):
        if X(k) not in cols:
            continue                     # not a graph variable (the tail after the signal: the chain's)
        cross = cols[X(k)][3:6] * scale[k, 3:6, None] * DRAG_SCALE[None]
        joint = np.block([[cov[k, 3:6, 3:6], cross], [cross.T, c_cov]])
        acc, dv, dc = poncelet_acceleration(state[k, 3:6], c)
        jac = np.c_[dv, dc]
        a[k], s[k] = acc, np.sqrt(np.maximum(np.diag(jac @ joint @ jac.T), 0.0))
        used[k] = 1.0
    return a, s, used


def _law_depth(marg: gtsam.GaussianBayesTree, chain, valid: np.ndarray, entry_x: float, scale: np.ndarray,
               c: np.ndarray) -> tuple[float, float]:
    """The drag law's penetration depth from the graph's own entry speed and
    (c0, c2), with the delta-method std of their joint marginal (the entry
    sample's velocity and the drag variable are correlated: both are fitted
    to the same samples inside)."""
    from .. import mechanics as mech

    ent = mech.crossing(chain, valid, entry_x, "before")
    if ent is None:
        return np.nan, np.nan
    k = ent["k"]
    joint = joint_marginal(marg, [X(k), DRAG])
    sc = np.r_[scale[k], DRAG_SCALE]
    joint = joint * np.outer(sc, sc)
    v = ent["velocity"]
    g = np.zeros((3, 14))
    g[0, 3:6] = v / np.linalg.norm(v)             # d|v| / dv
    g[1, 12], g[2, 13] = 1.0, 1.0
    cov3 = g @ joint @ g.T
    return mech.penetration_depth(np.r_[ent["speed"], c], cov3)


def _drag_setup(shot: Shot, run, xs: np.ndarray, ps: np.ndarray, first: int, n: int, through_only: bool = False,
                back_gain: np.ndarray | None = None) -> tuple[np.ndarray | None, np.ndarray | None, dict]:
    """``[graph] drag_model = "poncelet"``: each interval's fraction inside
    the target (from the RTS track) and the drag variable's start (the
    generalised least-squares fit of the RTS speeds,
    :func:`magfilter.mechanics.drag_law`, physical by its rule: the bounded
    fit where the free one is not, said in the text); (None, None, why) where the shot
    has no target or the RTS track does not cross it, where that fit is
    refused (its ``fit_status``), or (``through_only``, the ``auto`` rule)
    where the RTS track stops inside.  ``back_gain``: the chain's gains of
    the backward extension before the filter's first sample
    (:func:`magfilter.estimators.trajectory.extend_backward`'s ``backward_gain``),
    so that a filter starting inside the target or after it (a late start)
    still has the law fitted over the whole crossing.  The start's text gives
    the fit's std of c0 and c2 and their correlation: on a finite body seen
    through the point dipole's first pass the two are nearly degenerate
    (correlation near -1) and the start is ill-determined (e.g. c0 -1.9e5 +-
    0.9e5 m/s^2, c2 about twice the truth); the graph's solve moves it."""
    from .. import mechanics as mech

    if shot.entry_x is None or shot.exit_x is None:
        return None, None, {"auto_drag_model": "none (the shot has no target planes)"}
    chain = mech.rts_chain(run, shot.time, xs, ps, backward=back_gain)
    valid = np.zeros(shot.n_samples, bool)
    valid[first:n] = True
    valid &= np.all(np.isfinite(xs), axis=1)
    a, _, _ = mech.acceleration(chain, valid, (shot.entry_x, shot.exit_x))
    got = mech.drag_law(chain, a, valid, shot.entry_x, shot.exit_x)
    if got is None:
        return None, None, {"auto_drag_model": "none (the RTS track does not cross the target)"}
    law, facts = got
    if not law["fit_status"].startswith("ok"):
        # no start for the drag variable (the RTS speeds do not determine the
        # law, or do not give a physical one: mechanics.physical_law)
        return None, None, {"auto_drag_model": f"none (the RTS fit of the law: {law['fit_status']})"}
    if through_only and law["stopped_inside"]:
        return None, None, {"auto_drag_model": "none (the RTS track stops inside the target: the law is "
                                               "fitted to the smoothed speeds instead)", "stops": True}
    # a bounded fit (the free one not physical: sand_target late 1 % all, seed
    # 0, c0 = 2.9e5, c2 = -0.424; afrl_projectile at 25-35 kHz) says so
    refused = f"; {mech.bound_text(facts.bounded, facts.free_fit)}, refused" if facts.free_fit else ""
    speed = np.linalg.norm(xs[:, 3:6], axis=1)
    frac = inside_fractions(xs[:, 0], speed, shot.entry_x, shot.exit_x, DRAG_MIN_SPEED)
    frac[: max(first, 0)] = 0.0
    frac[max(n - 1, 0):] = 0.0
    start = np.array([law["c0"], law["c2"]])
    why = "from the RTS fit"
    ent = mech.crossings(xs[:, 0], valid, shot.entry_x)
    if back_gain is not None and ent.size and ent[0] < run.k0:
        why += (f" over the backward extension's samples too (the filter starts at sample {int(run.k0)}, "
                f"the entry crossing is at {int(ent[0])})")
    # the bounded fit's parameter at its bound (written as 0) is said so, not as a value +- std
    bound = [k in facts.bounded for k in ("c0", "c2")]
    said = [f"{k} at its bound (0)" if b else f"{k} = {v:.4g} +- {law[k + '_std']:.2g}"
            for k, v, b in (("c0", start[0], bound[0]), ("c2", start[1], bound[1]))]
    corr = "" if any(bound) else f"(correlation {law['c0_c2_corr']:.3f}) "
    return frac, start, {"auto_drag_model": f"poncelet inside the target ({int((frac > 0).sum())} intervals; "
                                            f"start {said[0]}, {said[1]} " + corr + why + refused + ")"}


DRAG_MIN_SPEED = 10.0
"""Speed (m/s) below which an interval gets no drag law (at rest)."""


def fixed_lag(shot: Shot, cfg: Config, progress: bool = False, ch=None, ch_info: dict | None = None) -> Track:
    """Causal fixed-lag smoothing: each sample's estimate ``lag`` s after it.

    ``[graph] fixedlag_solver = "filter"`` (default): the RTS recursion run
    back ``lag`` from the causal filter (:func:`magfilter.estimators.smoothing.fixed_lag_smooth`,
    the filter's own update and recovery); ``"gtsam"``: the factors below fed
    to ``gtsam.IncrementalFixedLagSmoother`` sample by sample.  ``ch``,
    ``ch_info``: the channels handed down, as for
    :func:`magfilter.estimators.trajectory.filter_shot`.
    """
    gc = cfg.graph
    if gc.fixedlag_solver == "filter":
        run, qa, qd, ch = trajectory.filter_shot(shot, cfg, progress, ch, ch_info, consider=True)
        lag_n = int(round(float(gc.lag) / float(np.median(np.diff(shot.time)))))
        # the offsets' error, which the filter takes as exact, in the smoothed covariances
        cons = kalman.consider_path(run, shot, ch.with_offset_noise(), float(cfg.model.model_error))
        x, p = smoothing.fixed_lag_smooth(run, shot.time, qa, qd, lag_n, cons)
        info = dict(run.info, q_accel=qa, q_dipole=qd, lag_s=float(gc.lag), lag_samples=lag_n,
                    fixedlag_solver="filter")
        return make_track(shot, "fixedlag", x, p, run.processed | np.isfinite(x[:, 0]), info, ch)
    ch = channels_of(shot, cfg) if ch is None else ch
    k0, x0, p0, info = initial_state(shot, cfg, ch)
    info.update(ch_info or {})
    qa, qd = float(cfg.model.q_accel), float(cfg.model.q_dipole)
    scale = state_scale(x0)
    model = _Model(shot, ch, np.broadcast_to(scale, (shot.n_samples, 12)), gc.robust, gc.robust_k, False)
    lag = float(gc.lag)
    smoother = gtsam.IncrementalFixedLagSmoother(lag * 1.5 + 4 * float(np.median(np.diff(shot.time))))
    n = shot.n_samples
    state = np.full((n, 12), np.nan)
    cov = np.full((n, 12, 12), np.nan)
    ss = np.outer(scale, scale)
    pending = k0
    last = k0 - 1
    guess = x0 / scale
    bar = tqdm(total=n - k0, desc="fixed-lag", unit="sample", disable=not progress, leave=False)

    emitted = np.zeros(n, bool)

    def emit(j: int) -> None:
        state[j] = smoother.calculateEstimateVector(X(j)) * scale
        cov[j] = smoother.marginalCovariance(X(j)) * ss
        emitted[j] = True

    for k in range(k0, n):
        g = gtsam.NonlinearFactorGraph()
        vals = gtsam.Values()
        stamps = gtsam.FixedLagSmootherKeyTimestampMap()
        if k == k0:
            g.add(_prior(k0, x0, p0, scale))
        else:
            f, qq = _scaled_dynamics(shot.time[k] - shot.time[k - 1], qa, qd, scale, scale)
            g.add(_motion_factor(k - 1, f, qq))
            guess = f @ smoother.calculateEstimateVector(X(k - 1))
        model.reweight({k: guess}, None, None)
        if model.mask[k].any():
            g.add(_voltage_factor(model, k))
        vals.insert(X(k), guess)
        stamps.insert((X(k), float(shot.time[k])))
        try:
            smoother.update(g, vals, stamps)
        except RuntimeError:
            # the projectile has left the array and the window is no longer
            # determined: stop here, the rest stays invalid
            info["stopped_at_sample"] = k
            break
        try:
            while pending <= k and shot.time[k] - shot.time[pending] >= lag - 1e-12:
                emit(pending)
                pending += 1
        except (RuntimeError, IndexError):
            info["stopped_at_sample"] = k
            break
        last = k
        bar.update(1)
    bar.close()
    try:
        while pending <= last:   # the record (or the window) ends: what there is
            emit(pending)
            pending += 1
    except (RuntimeError, IndexError):
        # a failed update can leave the window without its last keys
        pass
    info.update({"q_accel": qa, "q_dipole": qd, "lag_s": lag})
    valid = emitted
    return make_track(shot, "fixedlag", state, cov, valid, info, ch)


SIZE_CHECK_PROBABILITY = 0.999
"""The given-size check's level (:func:`_given_size_check`): the data
contradict the shot's cylinder when twice the drop in error the multipole of
unknown shape brings exceeds this quantile of chi^2 with one degree of freedom
per shape coefficient (the check's multipole has no lever: nested in the
cylinder's model)."""


def _given_size_check(shot: Shot, cfg: Config, ch, setup, current: tuple,
                      positions: np.ndarray) -> tuple[tuple | None, dict]:
    """Do the data contradict the given cylinder?  The multipole of unknown
    shape (c_3 .. c_7 started at the cylinder's exact moments,
    :func:`magfilter.physics.cylinder_multipole`) is solved from the
    cylinder's solution ``current`` at the same process noise and robust
    weights; twice the drop in error is a likelihood ratio, chi^2 with one
    degree of freedom per shape coefficient where the shot's body is the
    uniform cylinder it gives (the multipole of order 7 then reproduces it to
    its truncation error, 5e-5 of the field at 0.25 m from a 50 x 150 mm
    body, :func:`magfilter.physics.cylinder_multipole`).

    The check's multipole has no lever: with the drag law the lever's motion
    factors use ramped window edges (``WINDOW_RAMP``), the cylinder's graph
    the RTS track's step fractions, so a multipole with the lever is not
    nested in the cylinder (at d = 0 and the cylinder's moments it does not
    reproduce the cylinder's error) and the ratio is not chi^2: on
    afrl_projectile given its true size at 12.5 kHz, 0.1 %, it came out -12.9
    with the lever and +3.5 without (review 11, finding 1).  Where the
    multipole is used instead (``source = "auto"``), it is then solved with
    the lever from the check's solution.

    Returns
    -------
    alt : tuple or None
        Where ``[model] source = "auto"`` and the ratio exceeds
        ``SIZE_CHECK_PROBABILITY``'s quantile: the multipole's ``(model, graph,
        values, keys, reweight, info)`` to use instead; else None (an
        explicit ``cylinder`` is kept, with a warning when contradicted).
    info : dict
        ``auto_source_check`` (what was found and done),
        ``auto_source_check_lr``, ``auto_source_check_threshold``.
    """
    from scipy.stats import chi2

    model, graph, values, keys, reweight, info = current
    length, diameter = shot.magnet
    msource, _ = _source(shot, cfg, ch, positions, "multipole")
    start = gtsam.Values(values)
    start.insert(SHAPE, cylinder_multipole(length, diameter, int(SHAPE_ORDERS.max()))[SHAPE_ORDERS - 2] / SHAPE_SCALE)
    # without the lever: nested in the cylinder's model (see above)
    m2, g2, v2, k2, rw2 = setup(model.calibrate, model.gains, msource, start, model.weights, lever=False)
    v2, info2 = optimise(g2, v2, k2, rw2, int(cfg.graph.max_iterations), False)
    dof = m2.n_shape
    lr = 2.0 * (graph.error(values) - g2.error(v2))
    limit = float(chi2.ppf(SIZE_CHECK_PROBABILITY, dof))
    what = f"c3..c{int(SHAPE_ORDERS.max())}"
    size = f"{length * 1e3:.4g} x {diameter * 1e3:.4g} mm"
    out = {"auto_source_check_lr": float(lr), "auto_source_check_threshold": limit}
    if lr <= limit:
        out["auto_source_check"] = (f"the given cylinder ({size}) fits: the multipole of unknown shape ({what} free) "
                                    f"lowers twice the error by {lr:.3g} <= chi2_{dof} {SIZE_CHECK_PROBABILITY:.1%} "
                                    f"({limit:.3g})")
        return None, out
    found = (f"the data contradict the given cylinder ({size}): the multipole of unknown shape ({what} free) "
             f"lowers twice the error by {lr:.3g} > chi2_{dof} {SIZE_CHECK_PROBABILITY:.1%} ({limit:.3g})")
    if cfg.model.source == "auto":
        out["auto_source_check"] = found + "; the multipole of unknown shape is used (source = auto)"
        # the multipole used: with the lever where the drag law is the motion model, from the check's solution
        m3, g3, v3, k3, rw3 = setup(model.calibrate, model.gains, msource, v2, model.weights)
        if m3.lever_window is not None:
            m2, g2, rw2, k2 = m3, g3, rw3, k3
            v2, info2 = optimise(g3, v3, k3, rw3, int(cfg.graph.max_iterations), False)
        return (m2, g2, v2, k2, rw2, {**info2, **{k: v for k, v in info.items() if k.startswith("auto_")}}), out
    out["auto_source_check"] = found + "; kept (source = cylinder, as configured): its bands are too narrow"
    warnings.warn(f"{shot.source}: {out['auto_source_check']}", stacklevel=2)
    return None, out


def _source(shot: Shot, cfg: Config, ch, positions: np.ndarray,
            name: str | None = None) -> tuple[Measurement | None, dict]:
    """The measurement model ``[model] source`` asks for (``auto``: the
    shot's cylinder if it has a size, else the dipole), over disc-averaged
    coils when the shot gives their radius (the quadrature order from its
    measured error at the track's closest approach), and what was chosen."""
    name = cfg.model.source if name is None else name
    if name == "auto":
        name = "cylinder" if shot.magnet is not None else "dipole"
    radius = shot.coils.radius
    info = {"source_model": name}
    if name == "dipole" and radius is None:
        return None, info
    shape = None
    if name == "cylinder":
        if shot.magnet is None:
            raise MagfilterError(shot.source, "attr magnet_length",
                                 "[model] source = 'cylinder' needs the shot's magnet_length and magnet_diameter")
        shape = shot.magnet
    elif name == "multipole":
        shape = np.zeros(int(SHAPE_ORDERS.max()) - 1)
    order = 1
    if radius is not None:
        pos = positions[np.all(np.isfinite(positions), axis=1)]
        dmin = float(np.min(np.linalg.norm(pos[:, None] - shot.coils.position[None], axis=2))) if pos.size else 0.2
        order, err = disc_order(float(np.max(radius)), max(dmin, 2.0 * float(np.max(radius))), tol=1e-7)
        info.update(auto_disc_order=order, auto_disc_order_error=err)
    return Measurement(shot.coils.position, shot.coils.axis, shot.coils.sensitivity / ch.noise, name, shape,
                       radius, order), info


TEST_PROBABILITY = 0.999
"""The source-model test's level: the multipole replaces the dipole when the
score statistic exceeds this quantile of chi^2 with one degree of freedom
per shape coefficient."""


def score_null(model: _Model, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, keys: list,
               reweight, tmodel: _Model, tgraph: gtsam.NonlinearFactorGraph, first: int, n: int,
               max_iterations: int, draws: int | None = None) -> np.ndarray:
    """The score test's statistic on parametric-bootstrap records: the
    dipole's whitened voltages at its solution ``values`` plus noise of the
    model's variance (``1 + (model_error h)^2``), the dipole solved again
    from ``values`` and the test made (:func:`score_test` on ``tgraph``, the
    test's multipole graph); ``model`` and ``tmodel`` (the two graphs'
    voltage models) are left as they were.

    Each draw's robust and model-error weights are taken once, from its own
    residuals at ``values`` (``reweight``), and held through its solve: a
    weighted least-squares problem, a few Gauss-Newton steps.  It is the
    same null as the shot's own statistic (solved with its weights refreshed
    to convergence) because the draws start at the dipole's solution, so
    the weights they take there are the converged ones to first order
    (measured, session 17: held and refreshed draws differ by 0.06-0.18 in
    the score on twelve finite and point-dipole shots, 0.8 on one whose
    null's mean is 134, 2-3 % on two noise-free ones where the refreshed
    draws stop at the iteration cap; the same choice on the thirteen
    compared).  Refreshed at every step (as the shot's own solve does) the weights made each draw a
    fixed-point iteration that crept where the model-error floor dominates
    the noise (complex_manoeuvre started late, noise-free: 24-30 iterations,
    13.7 s CPU a draw, against 5.2 s held;
    ``benchmarks/results/hard_records_notes.md``, session 17).

    Returns
    -------
    (draws, 2) array
        Per draw, the statistic and the one-step ``c_3`` over its std (NaN
        where a solve failed); ``draws`` defaults to
        :data:`magfilter.estimators.common.SOURCE_NULL_DRAWS`.
    """
    draws = common.SOURCE_NULL_DRAWS if draws is None else int(draws)
    off = values.atVector(OFFSET) if model.calibrate else None
    gain = values.atVector(GAIN) if model.gains else None
    zhat, sd = model.z.copy(), np.ones_like(model.z)
    for k in range(first, n):
        h = model.predict(k, values.atVector(X(k)), False)[0]
        g = np.ones_like(h) if gain is None else gain
        zhat[k] = g * h + (0.0 if off is None else off)
        sd[k] = np.sqrt(1.0 + (model.model_error * g * h) ** 2)
    saved = (model.z, model.weights.copy(), tmodel.z, tmodel.weights.copy())
    rng = np.random.default_rng(common.SOURCE_NULL_SEED)
    out = np.full((draws, 2), np.nan)
    try:
        for d in range(draws):
            model.z = tmodel.z = zhat + sd * rng.standard_normal(zhat.shape)
            try:
                reweight(values)
                vd, _ = optimise(graph, gtsam.Values(values), keys, None, max_iterations)
                tv = gtsam.Values(vd)
                tv.insert(SHAPE, np.zeros(tmodel.n_shape))
                tmodel.weights = model.weights.copy()
                t = score_test(tgraph, tv)[1]
                out[d] = t["auto_source_score"], t["auto_source_shape_c3"] / t["auto_source_shape_c3_std"]
            except (RuntimeError, np.linalg.LinAlgError):
                pass
    finally:
        model.z, model.weights, tmodel.z, tmodel.weights = saved[0], saved[1], saved[2], saved[3]
    return out


def _null_test(test: dict, dof: int, null_draws: Callable[[], np.ndarray]) -> tuple[bool, dict]:
    """The source choice from the score test's ``test`` (:func:`score_test`'s
    attrs, ``dof`` shape coefficients) against its parametric-bootstrap null
    (``null_draws()``: :func:`score_null`'s array), run where the score
    exceeds the :data:`~magfilter.estimators.common.SOURCE_NULL_SCREEN`
    quantile of chi^2: the multipole where the score exceeds the null's
    :data:`TEST_PROBABILITY` quantile (:func:`~magfilter.estimators.common.null_threshold`)
    and the one-step ``c_3`` lies more than
    :func:`~magfilter.estimators.common.null_c3_level` of the null's
    deviations from its mean (3.85 at its 24 draws).  Returns whether the multipole is asked for,
    and ``test`` with the null's attrs and ``auto_source_model`` said.

    Measured (``benchmarks/results/finite_magnet.md``, session 13): on 40
    point-dipole shots (process-model 1 % and 0.1 % far, 1 % near,
    sand_target 1 %) the score's p under its null fell under 0.5 / 0.1 /
    0.05 / 0.01 on 23 / 5 / 4 / 1 (nominal 20 / 4 / 2 / 0.4), the
    choice was the dipole on all 40 and on the five 1 % far shots where
    chi^2's 0.999 quantile fired for rts or the graph in session 11 (seeds
    16, 67, 68, 127, 164); the nosed and uniform AFRL bodies at
    25 kHz, 1 % (and the nosed at 50 kHz) kept the multipole (5 of 5).  The score alone is not
    enough: on 1 % far seed 67 (a point dipole) its p is 2e-5, its c_3
    -2.5 null deviations.  The null costs 24 solves of the dipole (5-32 s
    a point-dipole shot, 21-46 s a finite one at 25-50 kHz, load 5-8)
    where it runs."""
    from scipy.stats import chi2

    score = test["auto_source_score"]
    screen = float(chi2.ppf(common.SOURCE_NULL_SCREEN, dof))
    test["auto_source_null_screen"] = screen
    if not score > screen:
        test["auto_source_model"] = (f"dipole (score test of the multipole's shape coefficients at the dipole's "
                                     f"solution: {score:.4g} <= {screen:.4g}, chi2_{dof}'s "
                                     f"{common.SOURCE_NULL_SCREEN:g} quantile: its bootstrap null not run)")
        return False, test
    t1 = time.perf_counter()
    null = np.asarray(null_draws(), float)
    thr, g, h = common.null_threshold(null[:, 0], TEST_PROBABILITY)
    c3 = common.null_deviation(test["auto_source_shape_c3"] / test["auto_source_shape_c3_std"], null[:, 1])
    level = common.null_c3_level(int(np.isfinite(null[:, 1]).sum()), TEST_PROBABILITY)
    keep = bool(score > thr and abs(c3) > level)
    test.update(auto_source_null_threshold=thr, auto_source_null_mean=float(np.nanmean(null[:, 0])),
                auto_source_null_p=common.null_p(score, g, h), auto_source_null_c3_z=c3,
                auto_source_null_draws=int(np.isfinite(null[:, 0]).sum()),
                auto_source_null_seconds=time.perf_counter() - t1)
    said = (f"the score test's statistic {score:.4g} (chi2_{dof}'s 0.999 quantile {test['auto_source_threshold']:.4g})"
            f" against its parametric-bootstrap null ({test['auto_source_null_draws']} draws at the dipole's "
            f"solution, mean {test['auto_source_null_mean']:.3g}): its {TEST_PROBABILITY:g} quantile {thr:.4g}, "
            f"p {test['auto_source_null_p']:.3g}; the one-step c3 {c3:.3g} of the null's deviations from its "
            f"mean (more than {level:.3g} needed)")
    test["auto_source_model"] = (f"multipole ({said}: both stand out)" if keep
                                 else f"dipole ({said}: they do not both stand out)")
    return keep, test


def score_test(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values) -> tuple[str, dict]:
    """The score (Lagrange multiplier) test of the multipole at the dipole's
    solution: ``values`` is that solution with the shape coefficients at 0,
    ``graph`` the multipole's factors.  One Gauss-Newton step ``dc`` of the
    shape and its marginal covariance ``S`` (from the same QR elimination)
    give the statistic ``dc' S^-1 dc`` (for Gaussian least squares the score
    statistic), chi^2 with one degree of freedom per coefficient under the
    dipole.

    Returns
    -------
    choice : "multipole" or "dipole"
    info : dict
        ``auto_source_model``, ``auto_source_score``,
        ``auto_source_threshold``, and the one-step shape estimates with
        their std (``auto_source_shape_c3``, ``auto_source_shape_c3_std`` ...).
    """
    from scipy.stats import chi2

    bayes = graph.linearize(values).eliminateMultifrontal(function=gtsam.EliminateQR)
    step = np.asarray(bayes.optimize().at(SHAPE))
    cov = marginal(bayes, SHAPE)
    stat = float(step @ np.linalg.solve(cov, step))
    limit = float(chi2.ppf(TEST_PROBABILITY, step.size))
    choice = "multipole" if stat > limit else "dipole"
    info = {"auto_source_model": choice, "auto_source_score": stat, "auto_source_threshold": limit}
    std = np.sqrt(np.diag(cov)) * SHAPE_SCALE
    for i, order in enumerate(SHAPE_ORDERS):
        info[f"auto_source_shape_c{order}"] = float(step[i] * SHAPE_SCALE[i])
        info[f"auto_source_shape_c{order}_std"] = float(std[i])
    return choice, info


def track(shot: Shot, config: Config | dict | None = None, progress: bool = False, method: str = "graph", ch=None,
          ch_info: dict | None = None) -> Track:
    """``graph`` (batch) or ``fixedlag`` (causal fixed-lag), with the
    channels ``ch`` the caller hands down (:mod:`magfilter.estimators.offsets`)."""
    cfg = as_config(config)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        if method == "fixedlag":
            return fixed_lag(shot, cfg, progress, ch, ch_info)
        tr = batch(shot, cfg, progress, ch, ch_info)
        if cfg.model.source == "auto" and shot.magnet is not None:
            tr.info["auto_source_model"] = (
                "cylinder (the shot's magnet_length and magnet_diameter)" if tr.info.get("source_model") == "cylinder"
                else "multipole (the shot gives a size, but the data contradict its cylinder: auto_source_check)")
        return tr
