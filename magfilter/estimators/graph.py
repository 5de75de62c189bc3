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
  (:func:`magfilter.estimators.ukf.extend_backward`);
- a motion factor between consecutive samples, ``s_{k+1} - F s_k`` with
  noise ``Q`` from the same discretised process model as the UKF;
- a coil-voltage factor per sample, ``w (h(x_k) - z_k)`` over the channels
  present at that sample (whitened voltages), with the analytic Jacobian of
  :mod:`magfilter.physics`; ``w`` are per-channel Huber weights (iteratively
  reweighted least squares: the weights are refreshed from the residuals at
  every iteration, so one spiky channel is down-weighted, not the sample);
- shot-wide calibration variables, every coil's DC offset (in noise units,
  prior 0 +- ``offset_prior``) and gain (prior 1 +- ``gain_prior``), which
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

import gtsam
import numpy as np
from tqdm import tqdm

from ..data import Shot, Track
from ..models import state_scale, transition, process_noise
from ..physics import jacobian_kernel, voltages_kernel
from .common import channels_of, first_pass_offsets, load_config, make_track
from .pointwise import initial_state
from . import ukf as ukf_mod

NAME = "graph"


def X(k: int) -> int:
    """Key of the state at sample k."""
    return gtsam.symbol("x", k)


OFFSET, GAIN = gtsam.symbol("o", 0), gtsam.symbol("g", 0)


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
                 gains: bool | None = None):
        """``scale`` is (N, 12): each sample's scale; ``calibrate`` turns on
        the offset variables, ``gains`` (default: as ``calibrate``) the gains."""
        self.z = (shot.voltage - ch.offset) / ch.noise
        self.mask = ch.usable(shot.voltage)
        self.z = np.where(self.mask, self.z, 0.0)
        self.pos_t = np.ascontiguousarray(shot.coils.position.T)
        self.axis_t = np.ascontiguousarray(shot.coils.axis.T)
        self.sens = shot.coils.sensitivity / ch.noise
        self.scale = scale
        if robust not in ("huber", "cauchy", "none"):
            raise ValueError(f"graph.robust must be huber, cauchy or none, got {robust!r}")
        self.robust, self.k = robust, float(k)
        self.calibrate = bool(calibrate)
        self.gains = self.calibrate if gains is None else bool(gains) and self.calibrate
        self.weights = np.ones_like(self.z)
        self._v = np.empty((1, self.z.shape[1]))
        self._j = np.empty((1, self.z.shape[1], 12))

    def predict(self, k: int, s: np.ndarray, jac: bool) -> tuple[np.ndarray, np.ndarray | None]:
        x = (s * self.scale[k])[None]
        voltages_kernel(x, self.pos_t, self.axis_t, self.sens, self._v)
        if not jac:
            return self._v[0].copy(), None
        jacobian_kernel(x, self.pos_t, self.axis_t, self.sens, self._j)
        return self._v[0].copy(), self._j[0] * self.scale[k][None]

    def residual(self, k: int, s: np.ndarray, off: np.ndarray | None, gain: np.ndarray | None,
                 jac: bool) -> tuple[np.ndarray, list[np.ndarray]]:
        use = self.mask[k]
        h, hj = self.predict(k, s, jac)
        g = np.ones_like(h) if gain is None else gain
        o = np.zeros_like(h) if off is None else off
        w = np.sqrt(self.weights[k])[use]
        r = w * (g * h + o - self.z[k])[use]
        jacs = []
        if jac:
            jacs.append(w[:, None] * (g[:, None] * hj)[use])
            if self.calibrate:
                c = h.size
                jacs.append(np.diag(w) @ np.eye(c)[use])
                if self.gains:
                    jacs.append(np.diag(w) @ np.diag(h)[use])
        return r, jacs

    def reweight(self, states: dict[int, np.ndarray], off, gain) -> int:
        """Robust weights from the current residuals (Huber: ``min(1, k/|r|)``;
        Cauchy: ``1 / (1 + (r/k)^2)``), with the model-error floor
        (``[model] model_error``, the variance ``1 + (model_error h)^2`` in
        noise units, ``h`` the predicted voltage, fixed at each iterate);
        returns how many are below 0.99."""
        me = float(getattr(self, "model_error", 0.0))
        if self.robust == "none" and me == 0.0:
            return 0
        for j, s in states.items():
            h, _ = self.predict(j, s, False)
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
    keys = [X(k)] + ([OFFSET] if model.calibrate else []) + ([GAIN] if model.gains else [])
    m = int(model.mask[k].sum())

    def error(this, values, H):
        s = values.atVector(X(k))
        off = values.atVector(OFFSET) if model.calibrate else None
        gain = values.atVector(GAIN) if model.gains else None
        r, jacs = model.residual(k, s, off, gain, H is not None)
        if H is not None:
            widths = [12] + [model.z.shape[1]] * (len(keys) - 1)
            _checked(r, jacs, widths)
            for i, j in enumerate(jacs):
                H[i] = j
        return _checked(r, [], [])

    return gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(m), keys, error)


def _motion_factor(k: int, fs: np.ndarray, qs: np.ndarray) -> gtsam.CustomFactor:
    """``s_{k+1} - F s_k`` with noise Q (both in the scaled states)."""
    def error(this, values, H):
        a, b = values.atVector(X(k)), values.atVector(X(k + 1))
        if H is not None:
            H[0] = -fs
            H[1] = np.eye(12)
        return b - fs @ a

    return gtsam.CustomFactor(gtsam.noiseModel.Gaussian.Covariance(qs), [X(k), X(k + 1)], error)


def _scaled_dynamics(dt: float, q_accel: float, q_dipole: float, scale_a: np.ndarray,
                     scale_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """F and Q from state ``a = x_k / scale_a`` to ``b = x_{k+1} / scale_b``."""
    f = transition(dt) * scale_a[None, :] / scale_b[:, None]
    q = process_noise(dt, q_accel, q_dipole) / np.outer(scale_b, scale_b)
    return f, q


def _prior(k0: int, x0: np.ndarray, p0: np.ndarray, scale: np.ndarray) -> gtsam.PriorFactorVector:
    return gtsam.PriorFactorVector(X(k0), x0 / scale, gtsam.noiseModel.Gaussian.Covariance(p0 / np.outer(scale, scale)))


def build_graph(shot: Shot, model: _Model, init: tuple, q: tuple[float, float], cfg: dict,
                n: int, first: int | None = None) -> gtsam.NonlinearFactorGraph:
    """All factors of samples ``first .. n-1`` of a shot (see the module
    docstring), with the prior ``init = (k0, x0, p0)`` on sample ``k0``
    (``first`` defaults to ``k0``; earlier samples are the backward extension)."""
    k0, x0, p0 = init
    first = k0 if first is None else first
    g = gtsam.NonlinearFactorGraph()
    g.add(_prior(k0, x0, p0, model.scale[k0]))
    for k in range(first, n):
        if k > first:
            f, qq = _scaled_dynamics(shot.time[k] - shot.time[k - 1], *q, model.scale[k - 1], model.scale[k])
            g.add(_motion_factor(k - 1, f, qq))
        if model.mask[k].any():
            g.add(_voltage_factor(model, k))
    if model.calibrate:
        c = shot.coils.position.shape[0]
        gc = cfg["graph"]
        g.add(gtsam.PriorFactorVector(OFFSET, np.zeros(c), gtsam.noiseModel.Isotropic.Sigma(c, gc["offset_prior"])))
        if model.gains:
            g.add(gtsam.PriorFactorVector(GAIN, np.ones(c), gtsam.noiseModel.Isotropic.Sigma(c, gc["gain_prior"])))
    return g


def _damped(lin: gtsam.GaussianFactorGraph, keys: list[tuple[int, int]], lam: float) -> gtsam.GaussianFactorGraph:
    d = gtsam.GaussianFactorGraph()
    d.push_back(lin)
    for key, dim in keys:
        d.add(gtsam.JacobianFactor(key, np.sqrt(lam) * np.eye(dim), np.zeros(dim), gtsam.noiseModel.Unit.Create(dim)))
    return d


def optimise(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, keys: list[tuple[int, int]],
             reweight=None, max_iterations: int = 30, progress: bool = False) -> tuple[gtsam.Values, dict]:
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
        if rel < 1e-10 or step < 1e-10:
            break
    bar.close()
    return values, {"iterations": it, "final_error": float(err), "initial_error": float(history[0]),
                    "optimise_seconds": time.perf_counter() - t0}


def batch(shot: Shot, cfg: dict, progress: bool = False) -> Track:
    """Batch factor-graph smoothing of a whole shot, initialised from RTS."""
    gc = cfg["graph"]
    run, qa, qd, ch = ukf_mod.filter_shot(shot, cfg, progress)
    xs, ps = ukf_mod.rts_smooth(run, shot.time, qa, qd)
    k0 = run.k0
    init = (k0, run.x_prior[k0], run.p_prior[k0])
    first = k0
    if shot.prior is None:
        # the samples between the trigger and the seed, as the RTS track has them
        xs, ps, back, _ = ukf_mod.extend_backward(shot, ch, xs, ps, k0, qa, qd, cfg)
        first = int(np.argmax(back)) if back.any() else k0
    with np.errstate(invalid="ignore"):
        scale = np.sqrt(np.abs(np.einsum("nii->ni", ps)))
    scale = np.where(np.isfinite(scale) & (scale > 0), scale, state_scale(init[1])[None])
    # the graph ends where the smoothed position is no longer determined (the
    # projectile gone from the array): beyond, the system is too ill-conditioned
    pstd = np.sqrt(np.nan_to_num(np.max(np.einsum("nii->ni", ps[:, :3, :3]), axis=1), nan=np.inf))
    seen = np.flatnonzero(pstd[k0:] < gc["max_position_std"]) + k0
    n_total, c = shot.n_samples, len(shot.coils)
    n = int(seen[-1]) + 1 if seen.size else k0 + 1
    # ... nor, where the noise is the floor (a noise-free record), beyond the
    # last sample where some channel sees the projectile (20 noise
    # deviations): the floor keeps the position std small long after the
    # signal is gone (on noisy shots this cut loses information: measured,
    # the gains of test_self_calibration 0.0066 -> 0.0096 rms)
    with np.errstate(invalid="ignore"):
        strong = np.flatnonzero(np.nan_to_num(np.nanmax(np.abs((shot.voltage - ch.offset) / ch.noise), axis=1)) > 20.0)
    # (also where the offsets come from the data: after the exit the weak far
    # field is confounded with them; measured on straight_yaw started 0.7 m
    # out with offsets: 0.52 mm with the cut, 1.37 mm without)
    cut = "floor" in ch.noise_source or ch.offset_source.startswith("first pass")
    if cut and strong.size and strong[-1] + 1 > k0:
        n = min(n, int(strong[-1]) + 1)
    cal = gc["calibrate"]
    # auto: offset variables where the first pass (ukf.filter_shot) found the
    # data ask for offsets no quiet pre-trigger measured
    from_data = ch.offset_source.startswith("first pass")
    want_off = cal in (True, "offsets") or (cal in ("auto", "test") and from_data)
    if cal in ("auto", "test"):
        why = ("offsets: variables (no quiet pre-trigger measured them; the first pass found them)" if want_off
               else "offsets: from the pre-trigger" if ch.offsets_measured
               else "offsets: not estimated (the first pass did not raise the likelihood)")
    else:
        why = f"as configured (calibrate = {cal})"

    def solve(offsets: bool, gains: bool):
        model = _Model(shot, ch, scale, gc["robust"], gc["robust_k"], offsets or gains, gains)
        model.model_error = float(cfg["model"].get("model_error", 0.0))
        values = gtsam.Values()
        keys = []
        for k in range(first, n):
            values.insert(X(k), xs[k] / scale[k])
            keys.append((X(k), 12))
        if model.calibrate:
            values.insert(OFFSET, np.zeros(c))
            keys.append((OFFSET, c))
        if model.gains:
            values.insert(GAIN, np.ones(c))
            keys.append((GAIN, c))
        graph = build_graph(shot, model, init, (qa, qd), cfg, n, first)

        def reweight(v: gtsam.Values) -> int:
            st = {k: v.atVector(X(k)) for k in range(first, n)}
            return model.reweight(st, v.atVector(OFFSET) if model.calibrate else None,
                                  v.atVector(GAIN) if model.gains else None)

        reweight(values)          # robust weights at the RTS solution
        values, info = optimise(graph, values, keys, reweight, int(gc["max_iterations"]), progress)
        return model, graph, values, info

    model, graph, values, info = solve(want_off, cal is True)
    if cal == "test":
        # likelihood-ratio test for the gains, against the fit without them
        m2, g2, v2, i2 = solve(True, True)
        used = int(model.mask.any(axis=0).sum())
        from scipy.stats import chi2 as _chi2
        lr = 2.0 * (info["final_error"] - i2["final_error"])
        info["auto_gain_lr"] = float(lr)
        if lr > _chi2.ppf(0.999, max(used, 1)):
            model, graph, values, info = m2, g2, v2, dict(i2, auto_gain_lr=float(lr))
            why += f"; gains: variables (likelihood ratio {lr:.3g} > chi2_{used} 99.9 %)"
        else:
            why += f"; gains: not calibrated (likelihood ratio {lr:.3g} <= chi2_{used} 99.9 %)"
    info["auto_calibration"] = why
    info["auto_model_error"] = float(cfg["model"].get("model_error", 0.0))
    t0 = time.perf_counter()
    # marginals from a QR elimination of the final linearisation: gtsam.Marginals
    # eliminates by Cholesky, which fails ("indeterminate") on long shots
    marg = graph.linearize(values).eliminateMultifrontal(function=gtsam.EliminateQR)
    state = np.full((n_total, 12), np.nan)
    cov = np.full((n_total, 12, 12), np.nan)
    for k in range(first, n):
        state[k] = values.atVector(X(k)) * scale[k]
        cov[k] = marg.marginalCovariance(X(k)) * np.outer(scale[k], scale[k])
    info["marginals_seconds"] = time.perf_counter() - t0
    info.update({"q_accel": qa, "q_dipole": qd, "robust": gc["robust"],
                 "downweighted_measurements": int((model.weights < 0.99).sum())})
    info.update({k: v for k, v in run.info.items() if k.startswith("auto_") and k not in info})
    if model.calibrate:
        info["offset_estimate_V"] = values.atVector(OFFSET) * ch.noise
        try:
            info["offset_std_V"] = np.sqrt(np.diag(marg.marginalCovariance(OFFSET))) * ch.noise
        except RuntimeError:
            info["offset_std_V"] = np.full(c, np.nan)
    if model.gains:
        info["gain_estimate"] = values.atVector(GAIN)
        try:
            info["gain_std"] = np.sqrt(np.diag(marg.marginalCovariance(GAIN)))
        except RuntimeError:
            info["gain_std"] = np.full(c, np.nan)
    valid = np.zeros(n_total, bool)
    valid[first:n] = True
    info["graph_samples"] = n - first
    info["backward_samples"] = k0 - first
    return make_track(shot, "graph", state, cov, valid, info, ch)


def fixed_lag(shot: Shot, cfg: dict, progress: bool = False) -> Track:
    """Causal fixed-lag smoothing: each sample's estimate ``lag`` s after it."""
    gc = cfg["graph"]
    ch = channels_of(shot, cfg)
    ch, oinfo = first_pass_offsets(shot, ch, cfg)   # offsets a pre-trigger did not measure
    k0, x0, p0, info = initial_state(shot, cfg, ch)
    info.update(oinfo)
    qa, qd = float(cfg["model"]["q_accel"]), float(cfg["model"]["q_dipole"])
    scale = state_scale(x0)
    model = _Model(shot, ch, np.broadcast_to(scale, (shot.n_samples, 12)), gc["robust"], gc["robust_k"], False)
    lag = float(gc["lag"])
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


def track(shot: Shot, config: dict | None = None, progress: bool = False, method: str = "graph") -> Track:
    """``graph`` (batch) or ``fixedlag`` (causal fixed-lag)."""
    cfg = config or load_config()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return fixed_lag(shot, cfg, progress) if method == "fixedlag" else batch(shot, cfg, progress)
