"""Causal unscented Kalman filter on the raw coil voltages, and its RTS smoother.

The algorithm is filterpy's ``UnscentedKalmanFilter`` (van der Merwe scaled
sigma points), which is the reference this file is tested against:

predict (the process model is linear, so the unscented transform of the
prior is exactly)::

    x- = F x,   P- = F P F^T + Q                  (magfilter.models)

update, with sigma points ``X_i`` of ``(x-, P-)``, weights ``Wm, Wc``,
whitened voltages ``z = (V - offset) / sigma`` and ``R = I``::

    Z_i = h(X_i)                                  (all sigma points at once)
    zp  = sum Wm_i Z_i
    S   = sum Wc_i (Z_i - zp)(Z_i - zp)^T + I
    Pxz = sum Wc_i (X_i - x-)(Z_i - zp)^T
    K   = Pxz S^-1,   x = x- + K (z - zp),   P = P- - K S K^T

Channels that are missing (NaN) or whose normalised innovation
``|z_c - zp_c| / sqrt(S_cc)`` exceeds ``gate`` are left out of that update and
reported.  The state is scaled (:func:`magfilter.models.state_scale`) so that
its components are of order one; covariances are symmetrised after every
step and repaired with diagonal jitter if a Cholesky factorisation fails.

The fast path is one compiled loop over the samples (numba).  The reference
path drives filterpy's own class one sample at a time (``backend = "filterpy"``).

The RTS smoother uses each step's own F and Q (filterpy 2.0.0's
``rts_smoother`` ignores its ``Qs`` argument, filterpy issue #287).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field

import numpy as np
from numba import njit
from scipy.stats import chi2

from ..data import Shot, Track
from ..models import process_noise, state_scale, transition, transitions
from ..physics import voltages_kernel
from ..preprocess import analyse_channels
from .common import channels_of, first_pass_offsets, load_config, make_track
from .pointwise import initial_state

NAME = "ukf"


def merwe_weights(n: int, alpha: float, beta: float, kappa: float) -> tuple[np.ndarray, np.ndarray, float]:
    """Van der Merwe scaled sigma-point weights (filterpy's ``MerweScaledSigmaPoints``).

    Returns
    -------
    wm, wc : (2n+1,) arrays
    c : float
        ``n + lambda``, the squared spread.
    """
    lam = alpha ** 2 * (n + kappa) - n
    c = n + lam
    wm = np.full(2 * n + 1, 0.5 / c)
    wc = wm.copy()
    wm[0] = lam / c
    wc[0] = lam / c + (1.0 - alpha ** 2 + beta)
    return wm, wc, c


# --------------------------------------------------------------------------
# compiled kernels


@njit(cache=True)
def _cholesky(a: np.ndarray, out: np.ndarray) -> bool:
    """Lower Cholesky factor of a symmetric matrix into ``out``; False if not PD."""
    n = a.shape[0]
    for j in range(n):
        s = a[j, j]
        for k in range(j):
            s -= out[j, k] * out[j, k]
        if not s > 0.0:
            return False
        d = math.sqrt(s)
        out[j, j] = d
        for i in range(j + 1, n):
            s = a[i, j]
            for k in range(j):
                s -= out[i, k] * out[j, k]
            out[i, j] = s / d
        for i in range(j):
            out[i, j] = 0.0
    return True


@njit(cache=True)
def _chol_repair(p: np.ndarray, out: np.ndarray) -> int:
    """Cholesky with growing diagonal jitter; returns the number of repairs."""
    n = p.shape[0]
    if _cholesky(p, out):
        return 0
    scale = 0.0
    for i in range(n):
        scale = max(scale, abs(p[i, i]))
    jit = 1e-12 * max(scale, 1e-300)
    tries = 0
    q = p.copy()
    while tries < 40:
        tries += 1
        for i in range(n):
            q[i, i] = p[i, i] + jit
        if _cholesky(q, out):
            for i in range(n):
                p[i, i] = q[i, i]
            return tries
        jit *= 10.0
    return tries


@njit(cache=True, fastmath=True, error_model="numpy")
def _run(x0, p0, dts, z, zmask, q_accel, q_dipole, scale, position_t, axis_t, sens, wm, wc, spread, gate,
         xs, ps, xpr, ppr, nis, nused, loglik, rejected, repairs):
    """The whole filter over N samples (scaled state).

    x0, p0 : scaled initial mean and covariance at sample 0 (before its update)
    dts : (N,) step before each sample (dts[0] unused)
    z : (N, C) whitened voltages; zmask : (N, C) bool, usable
    position_t, axis_t : (3, C) coil geometry; sens : (C,) whitened sensitivity
    Outputs (scaled): xs, ps posterior; xpr, ppr prior; nis, nused, loglik per
    sample; rejected (N, C) gated channels; repairs count.
    """
    n_s = x0.shape[0]
    nsig = 2 * n_s + 1
    nsamp, nc = z.shape
    x = x0.copy()
    p = p0.copy()
    lo = np.empty((n_s, n_s))
    sig = np.empty((nsig, n_s))
    sig_si = np.empty((nsig, n_s))
    hz = np.empty((nsig, nc))
    hu = np.empty((nsig, nc))
    zw = np.empty((nsig, nc))
    xw = np.empty((nsig, n_s))
    zp = np.empty(nc)
    ls = np.empty((nc, nc))
    use = np.empty(nc, np.int64)
    y = np.empty(nc)
    fm = np.eye(n_s)
    qm = np.zeros((n_s, n_s))
    sq = math.sqrt(spread)
    for k in range(nsamp):
        if k > 0:
            dt = dts[k]
            for i in range(3):
                fm[i, 3 + i] = dt * scale[3 + i] / scale[i]
                fm[6 + i, 9 + i] = dt * scale[9 + i] / scale[6 + i]
            d2, d3 = dt * dt / 2.0, dt * dt * dt / 3.0
            for i in range(3):
                for a, b, qq in ((i, 3 + i, q_accel), (6 + i, 9 + i, q_dipole)):
                    qm[a, a] = qq * d3 / (scale[a] * scale[a])
                    qm[a, b] = qq * d2 / (scale[a] * scale[b])
                    qm[b, a] = qm[a, b]
                    qm[b, b] = qq * dt / (scale[b] * scale[b])
            x = fm @ x
            p = fm @ p @ fm.T + qm
        p = 0.5 * (p + p.T)
        xpr[k] = x
        ppr[k] = p
        repairs[0] += _chol_repair(p, lo)
        # sigma points (rows), as filterpy: x, x + sqrt(c) L[:, i], x - sqrt(c) L[:, i]
        for j in range(n_s):
            sig[0, j] = x[j]
        for i in range(n_s):
            for j in range(n_s):
                sig[1 + i, j] = x[j] + sq * lo[j, i]
                sig[1 + n_s + i, j] = x[j] - sq * lo[j, i]
        for i in range(nsig):
            for j in range(n_s):
                sig_si[i, j] = sig[i, j] * scale[j]
                xw[i, j] = wc[i] * (sig[i, j] - x[j])
        voltages_kernel(sig_si, position_t, axis_t, sens, hz)
        m = 0
        for c in range(nc):
            if zmask[k, c]:
                use[m] = c
                m += 1
        accepted = False
        s_mat = np.empty((0, 0))
        while m > 0:
            hm = hu[:, :m]
            for i in range(nsig):
                for a in range(m):
                    hm[i, a] = hz[i, use[a]]
            for a in range(m):
                zp[a] = 0.0
            for i in range(nsig):
                for a in range(m):
                    zp[a] += wm[i] * hm[i, a]
            for i in range(nsig):
                for a in range(m):
                    hm[i, a] -= zp[a]
                    zw[i, a] = wc[i] * hm[i, a]
            s_mat = np.ascontiguousarray(zw[:, :m]).T @ np.ascontiguousarray(hm)
            worst = -1
            worst_v = gate
            for a in range(m):
                s_mat[a, a] += 1.0
                y[a] = z[k, use[a]] - zp[a]
                v = abs(y[a]) / math.sqrt(s_mat[a, a])
                if v > worst_v:
                    worst_v = v
                    worst = a
            if worst >= 0:
                # per-channel gate on the normalised innovation: drop the worst, redo
                rejected[k, use[worst]] = True
                for a in range(worst, m - 1):
                    use[a] = use[a + 1]
                m -= 1
                continue
            accepted = True
            break
        nused[k] = m
        if not accepted or not _cholesky(s_mat, ls):
            if accepted:
                repairs[0] += 1
            xs[k] = x
            ps[k] = p
            continue
        # with S = L L^T and B = L^-1 Pxz^T:  K y = B^T (L^-1 y),  K S K^T = B^T B
        bt = np.ascontiguousarray(hu[:, :m]).T @ xw
        for i in range(m):
            for kk in range(i):
                f = ls[i, kk]
                for r in range(n_s):
                    bt[i, r] -= f * bt[kk, r]
            f = 1.0 / ls[i, i]
            for r in range(n_s):
                bt[i, r] *= f
        w = y[:m].copy()
        for i in range(m):
            s_ = w[i]
            for kk in range(i):
                s_ -= ls[i, kk] * w[kk]
            w[i] = s_ / ls[i, i]
        val = 0.0
        logdet = 0.0
        for i in range(m):
            val += w[i] * w[i]
            logdet += 2.0 * math.log(ls[i, i])
        nis[k] = val
        loglik[k] = -0.5 * (val + logdet + m * math.log(2.0 * math.pi))
        x = x + bt.T @ w
        p = p - bt.T @ bt
        p = 0.5 * (p + p.T)
        xs[k] = x
        ps[k] = p


# --------------------------------------------------------------------------


@dataclass
class FilterRun:
    """Everything a filter pass leaves behind (SI units, all samples).

    Samples before ``k0`` are not processed (``processed`` False).
    """

    x: np.ndarray
    p: np.ndarray
    x_prior: np.ndarray
    p_prior: np.ndarray
    nis: np.ndarray
    n_used: np.ndarray
    loglik: np.ndarray
    rejected: np.ndarray
    processed: np.ndarray
    k0: int
    repairs: int = 0
    info: dict = field(default_factory=dict)


def _whiten(shot: Shot, ch) -> tuple[np.ndarray, np.ndarray]:
    z = (shot.voltage - ch.offset) / ch.noise
    mask = ch.usable(shot.voltage)
    return np.where(mask, z, 0.0), mask


def run_filter(shot: Shot, q_accel: float, q_dipole: float, init: tuple[int, np.ndarray, np.ndarray],
               ch=None, alpha: float = 1.0, beta: float = 2.0, kappa: float = 0.0, gate: float = 6.0,
               backend: str = "fast") -> FilterRun:
    """Run the UKF over a shot from an initial state.

    Parameters
    ----------
    shot : Shot
    q_accel, q_dipole : float
        Process-noise spectral densities.
    init : (k0, x0, p0)
        First processed sample and the prior there (before its update).
    ch : Channels, optional
        Offsets and noise (default: :func:`analyse_channels`).
    alpha, beta, kappa : float
        Sigma-point parameters.
    gate : float
        Per-channel innovation gate, in standard deviations (``inf`` for none).
    backend : {'fast', 'filterpy'}
    """
    ch = analyse_channels(shot) if ch is None else ch
    k0, x0, p0 = init
    z, mask = _whiten(shot, ch)
    n, c = z.shape
    coils = shot.coils
    sens = coils.sensitivity / ch.noise
    wm, wc, spread = merwe_weights(12, alpha, beta, kappa)
    scale = state_scale(x0)
    dts = np.r_[0.0, np.diff(shot.time)][k0:]
    m = n - k0
    xs, ps, xpr, ppr = np.zeros((m, 12)), np.zeros((m, 12, 12)), np.zeros((m, 12)), np.zeros((m, 12, 12))
    nis, loglik = np.full(m, np.nan), np.full(m, np.nan)
    nused = np.zeros(m, np.int64)
    rej = np.zeros((m, c), bool)
    repairs = np.zeros(1, np.int64)
    if backend == "fast":
        _run(x0 / scale, p0 / np.outer(scale, scale), dts, np.ascontiguousarray(z[k0:]),
             np.ascontiguousarray(mask[k0:]), float(q_accel), float(q_dipole), scale,
             np.ascontiguousarray(coils.position.T), np.ascontiguousarray(coils.axis.T), sens, wm, wc, spread,
             float(gate), xs, ps, xpr, ppr, nis, nused, loglik, rej, repairs)
        xs, xpr = xs * scale, xpr * scale
        ss = np.outer(scale, scale)
        ps, ppr = ps * ss, ppr * ss
    elif backend == "filterpy":
        _run_filterpy(shot, z[k0:], mask[k0:], sens, q_accel, q_dipole, x0, p0, dts, alpha, beta, kappa,
                      xs, ps, xpr, ppr, nis, nused)
    else:
        raise ValueError(f"unknown backend {backend!r}")

    def full(a: np.ndarray, fill: float = np.nan) -> np.ndarray:
        out = np.full((n,) + a.shape[1:], fill, dtype=a.dtype if a.dtype == bool else float)
        out[k0:] = a
        return out

    processed = np.zeros(n, bool)
    processed[k0:] = True
    return FilterRun(full(xs), full(ps), full(xpr), full(ppr), full(nis), full(nused.astype(float), 0.0),
                     full(loglik), full(rej, False) if rej.size else np.zeros((n, c), bool), processed,
                     k0, int(repairs[0]))


def _run_filterpy(shot, z, mask, sens, q_accel, q_dipole, x0, p0, dts, alpha, beta, kappa,
                  xs, ps, xpr, ppr, nis, nused) -> None:
    """The reference: filterpy's UKF, one sample at a time, no gating."""
    from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter

    from ..physics import coil_voltages

    coils = shot.coils
    pts = MerweScaledSigmaPoints(12, alpha=alpha, beta=beta, kappa=kappa)
    ukf = UnscentedKalmanFilter(12, z.shape[1], 1.0, hx=None, fx=lambda x, dt: transition(dt) @ x, points=pts)
    ukf.x, ukf.P = x0.copy(), p0.copy()
    for k in range(z.shape[0]):
        if k > 0:
            ukf.Q = process_noise(dts[k], q_accel, q_dipole)
            ukf.predict(dt=dts[k])
        else:
            ukf.sigmas_f = ukf.points_fn.sigma_points(ukf.x, ukf.P)
        xpr[k], ppr[k] = ukf.x, ukf.P
        cols = np.flatnonzero(mask[k])
        hx = lambda s, cols=cols: coil_voltages(s[None], coils.position[cols], coils.axis[cols], sens[cols])[0]  # noqa: E731
        ukf.update(z[k, cols], R=np.eye(cols.size), hx=hx)
        xs[k], ps[k] = ukf.x, ukf.P
        nis[k] = float(ukf.y @ ukf.SI @ ukf.y)
        nused[k] = cols.size


def rts_smooth(run: FilterRun, times: np.ndarray, q_accel: float, q_dipole: float) -> tuple[np.ndarray, np.ndarray]:
    """Rauch-Tung-Striebel smoother over a stored filter run, with each
    step's own F and Q (non-uniform time axes).

    Returns
    -------
    x : (N, 12) array, p : (N, 12, 12) array
        NaN before the run's first sample.
    """
    k0 = run.k0
    n = times.shape[0]
    xs, ps = run.x.copy(), run.p.copy()
    fs, _ = transitions(times[k0:], q_accel, q_dipole)
    for k in range(n - 2, k0 - 1, -1):
        f = fs[k - k0]
        pp = run.p_prior[k + 1]
        scale = np.sqrt(np.abs(np.diag(pp))) + 1e-300
        ppn = pp / np.outer(scale, scale)
        gain_t = np.linalg.solve(ppn, (f @ run.p[k]) / scale[:, None]) / scale[:, None]
        gain = gain_t.T
        xs[k] = run.x[k] + gain @ (xs[k + 1] - run.x_prior[k + 1])
        pk = run.p[k] + gain @ (ps[k + 1] - pp) @ gain.T
        ps[k] = 0.5 * (pk + pk.T)
    return xs, ps


REVERSE = np.r_[[1.0] * 3, [-1.0] * 3, [1.0] * 3, [-1.0] * 3]
"""Time reversal of the state: position and moment stay, their rates change sign."""


def extend_backward(shot: Shot, ch, x: np.ndarray, p: np.ndarray, k0: int, q_accel: float, q_dipole: float,
                    cfg: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
    """Smoothed estimates before the filter's first sample, by a UKF run
    backward in time from the smoothed state at ``k0`` down to the trigger.

    Reversing time keeps position and moment, flips velocity and dipole rate,
    and flips the sign of every voltage (``V`` is linear in the rates); the
    same filter then runs on the reversed record, starting from the smoothed
    estimate at ``k0`` predicted one step back (so no sample is used twice).
    The estimate at ``k < k0`` is then conditioned on the samples from ``k`` to
    the end: all but the weak ones before ``k``, where the projectile is
    farther away.

    Returns
    -------
    x, p : the smoothed arrays with samples ``trigger .. k0-1`` filled in
    extended : (N,) bool array, the samples filled in
    info : dict, ``backward_samples`` and ``backward_gated``
    """
    import dataclasses

    from ..models import process_noise, transition

    n = shot.n_samples
    start = max(int(ch.trigger), 0)
    extended = np.zeros(n, bool)
    if k0 - start < 1:
        return x, p, extended, {"backward_samples": 0}
    rev = slice(None, start - 1 if start > 0 else None, -1)        # samples n-1 .. start
    rshot = Shot(-shot.time[rev], -shot.voltage[rev], shot.coils, noise_std=shot.noise_std, source=shot.source)
    rch = dataclasses.replace(ch, offset=-ch.offset, saturated=ch.saturated[rev], spikes=ch.spikes[rev])
    kr = n - 1 - k0
    dt = float(shot.time[k0] - shot.time[k0 - 1])
    f = transition(dt)
    xr = REVERSE * x[k0]
    pr = REVERSE[:, None] * p[k0] * REVERSE[None]
    u = cfg["ukf"]
    run = run_filter(rshot, q_accel, q_dipole, (kr + 1, f @ xr, f @ pr @ f.T + process_noise(dt, q_accel, q_dipole)),
                     rch, u["alpha"], u["beta"], u["kappa"], u["gate"], u.get("backend", "fast"))
    x, p = x.copy(), p.copy()
    idx = np.arange(kr + 1, rshot.n_samples)
    orig = n - 1 - idx
    x[orig] = REVERSE * run.x[idx]
    p[orig] = REVERSE[:, None] * run.p[idx] * REVERSE[None]
    extended[orig] = True
    return x, p, extended, {"backward_samples": int(idx.size), "backward_gated": int(run.rejected.sum())}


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


def estimate_process_noise(shot: Shot, init: tuple, ch, cfg: dict, progress: bool = False) -> tuple[float, float, dict]:
    """Maximum innovation likelihood for ``(q_accel, q_dipole)``.

    A Nelder-Mead search over ``log10 q`` of the filter's log-likelihood
    (a sum of ``log N(y; 0, S)`` over the samples where some channel exceeds
    20 noise deviations), started from the configured values.  Each
    evaluation is one fast filter pass.
    """
    from scipy.optimize import minimize
    from tqdm import tqdm

    u = cfg["ukf"]
    bar = tqdm(desc="estimating q", unit="pass", disable=not progress, leave=False)

    # only samples where the projectile is seen: the long flight far from the
    # array says little about the motion inside it and would pull q down
    seen = np.nan_to_num(np.nanmax(np.abs((shot.voltage - ch.offset) / ch.noise), axis=1)) > 20.0

    def negll(lq: np.ndarray) -> float:
        bar.update(1)
        r = run_filter(shot, 10 ** lq[0], 10 ** lq[1], init, ch, u["alpha"], u["beta"], u["kappa"], u["gate"])
        ll = np.nansum(r.loglik[seen])
        # a rejected channel removes its term: penalise so the gate cannot buy likelihood
        ll -= 0.5 * u["gate"] ** 2 * float(r.rejected.sum())
        return -ll if np.isfinite(ll) else 1e300

    x0 = np.log10([cfg["model"]["q_accel"], cfg["model"]["q_dipole"]])
    res = minimize(negll, x0, method="Nelder-Mead",
                   options={"xatol": 0.05, "fatol": 0.5, "maxfev": 80, "initial_simplex":
                            np.array([x0, x0 + [1.0, 0.0], x0 + [0.0, 1.0]])})
    bar.close()
    qa, qd = 10 ** res.x
    return float(qa), float(qd), {"q_estimated": True, "q_passes": int(res.nfev)}


def filter_shot(shot: Shot, cfg: dict, progress: bool = False) -> tuple[FilterRun, float, float, object]:
    """Initialise (pointwise seed), optionally estimate q, and run the UKF.

    Returns the run, the q values used, and the channel analysis.
    """
    ch = channels_of(shot, cfg)
    ch, oinfo = first_pass_offsets(shot, ch, cfg)   # offsets a pre-trigger did not measure
    k0, x0, p0, info = initial_state(shot, cfg, ch)
    info.update(oinfo)
    u = cfg["ukf"]
    qa, qd = float(cfg["model"]["q_accel"]), float(cfg["model"]["q_dipole"])
    if cfg["model"].get("estimate_noise", False):
        qa, qd, qinfo = estimate_process_noise(shot, (k0, x0, p0), ch, cfg, progress)
        info.update(qinfo)
    run = run_filter(shot, qa, qd, (k0, x0, p0), ch, u["alpha"], u["beta"], u["kappa"], u["gate"],
                     u.get("backend", "fast"))
    run.info.update(info)
    return run, qa, qd, ch


def track(shot: Shot, config: dict | None = None, progress: bool = False, method: str = "ukf") -> Track:
    """Causal UKF (``method='ukf'``) or UKF + RTS smoother (``'rts'``)."""
    cfg = config or load_config()
    run, qa, qd, ch = filter_shot(shot, cfg, progress)
    valid = run.processed
    extra: dict = {}
    if method == "rts":
        x, p = rts_smooth(run, shot.time, qa, qd)
        if shot.prior is None:
            x, p, back, extra = extend_backward(shot, ch, x, p, run.k0, qa, qd, cfg)
            valid = valid | back
    else:
        x, p = run.x, run.p
    div = divergence_flags(run, int(cfg["ukf"]["divergence_window"]))
    rejected = run.rejected.sum(axis=0)
    info = dict(run.info)
    info.update({"q_accel": qa, "q_dipole": qd, "covariance_repairs": run.repairs,
                 "diverging_samples": int(div.sum()), "diverged": bool(div.any()),
                 "channels_gated": ",".join(f"{shot.coils.name[c]}:{int(rejected[c])}"
                                            for c in np.flatnonzero(rejected)),
                 "mean_nis_per_channel": float(np.nansum(run.nis) / max(np.sum(run.n_used), 1))})
    if div.any():
        warnings.warn(f"{shot.source}: the filter's innovations left their chi-square bounds on "
                      f"{int(div.sum())} samples (flagged in the track's diverging_samples)", stacklevel=2)
    info.update(extra)
    return make_track(shot, method, x, p, valid, info, ch)


@dataclass
class Estimate:
    """One causal estimate: state (12,), covariance (12, 12), and whether the
    filter is running yet (False while it waits for the signal to rise)."""

    time: float
    state: np.ndarray
    covariance: np.ndarray
    valid: bool
    nis: float = float("nan")
    channels_used: int = 0


class Tracker:
    """Streaming UKF: feed samples as they arrive, get causal estimates.

    The first ``pretrigger`` samples fix each channel's offset and noise
    (unless ``noise_std`` is given).  Samples are buffered until the pointwise
    seed can start the filter (:func:`magfilter.estimators.pointwise.initial_state`,
    tried every ``retry`` samples once some channel exceeds ``start_level``
    noise deviations); the buffer is then
    filtered at once and every later sample costs one compiled update.

    Parameters
    ----------
    coils : CoilArray
    config : dict, optional
        As :func:`magfilter.estimators.common.load_config` returns.
    noise_std : (C,) array, optional
        Known channel noise, V.
    pretrigger : int
        Samples of the quiet record start used for offsets and noise.
    retry : int
        Samples between attempts to start the filter.
    start_level : float
        Attempts begin once some channel exceeds this many noise deviations.

    Attributes
    ----------
    init : (k0, x0, p0)
        The seed the filter started from (once running).
    """

    def __init__(self, coils, config: dict | None = None, noise_std: np.ndarray | None = None,
                 pretrigger: int = 200, retry: int = 16, start_level: float = 50.0):
        self.coils = coils
        self.cfg = config or load_config()
        self.noise_std = noise_std
        self.pretrigger = int(pretrigger)
        self.retry = int(retry)
        self.start_level = float(start_level)
        self.init = None
        self._quiet = None
        self._t: list[float] = []
        self._v: list[np.ndarray] = []
        self._state: tuple[np.ndarray, np.ndarray] | None = None
        self._ch = None
        self._last_try = -10 ** 9
        u = self.cfg["ukf"]
        self._w = merwe_weights(12, u["alpha"], u["beta"], u["kappa"])
        self._scale: np.ndarray | None = None

    @property
    def running(self) -> bool:
        """True once the filter has started."""
        return self._state is not None

    def _shot(self) -> Shot:
        return Shot(np.asarray(self._t), np.asarray(self._v), self.coils, noise_std=self.noise_std,
                    source="stream")

    def _try_start(self) -> list[Estimate]:
        from ..data import MagfilterError

        shot = self._shot()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            ch = analyse_channels(shot)
        if ch.trigger >= shot.n_samples - 1 or ch.n_pretrigger == 0:
            return []
        try:
            init = initial_state(shot, self.cfg, ch)[:3]
        except MagfilterError:
            return []
        self._ch = ch
        self.init = init
        u = self.cfg["ukf"]
        run = run_filter(shot, self.cfg["model"]["q_accel"], self.cfg["model"]["q_dipole"], init, ch,
                         u["alpha"], u["beta"], u["kappa"], u["gate"])
        self._state = (run.x[-1], run.p[-1])
        self._scale = state_scale(init[1])
        return [Estimate(float(shot.time[k]), run.x[k], run.p[k], True, float(run.nis[k]), int(run.n_used[k]))
                for k in range(run.k0, shot.n_samples)]

    def step(self, t: float, voltages: np.ndarray) -> list[Estimate]:
        """Add one sample; returns the estimates that became available: none
        while waiting, the whole backlog when the filter starts, then one per
        sample."""
        v = np.asarray(voltages, float)
        if not self.running:
            self._t.append(float(t))
            self._v.append(v)
            n = len(self._t)
            if n == self.pretrigger:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    self._quiet = analyse_channels(self._shot())
            if n > self.pretrigger and n - self._last_try >= self.retry:
                q = self._quiet
                if np.nanmax(np.abs(v - q.offset) / q.noise) > self.start_level:
                    self._last_try = n
                    return self._try_start()
            return []
        x, p = self._state
        dt = float(t) - self._t[-1]
        self._t.append(float(t))
        f = transition(dt)
        xp = f @ x
        pp = f @ p @ f.T + process_noise(dt, self.cfg["model"]["q_accel"], self.cfg["model"]["q_dipole"])
        ch, sc, u = self._ch, self._scale, self.cfg["ukf"]
        z = ((v - ch.offset) / ch.noise)[None]
        mask = np.isfinite(z)
        out = [np.zeros((1, 12)), np.zeros((1, 12, 12)), np.zeros((1, 12)), np.zeros((1, 12, 12)),
               np.full(1, np.nan), np.zeros(1, np.int64), np.full(1, np.nan), np.zeros((1, v.size), bool),
               np.zeros(1, np.int64)]
        wm, wc, spread = self._w
        _run(xp / sc, pp / np.outer(sc, sc), np.zeros(1), np.where(mask, z, 0.0), mask,
             float(self.cfg["model"]["q_accel"]), float(self.cfg["model"]["q_dipole"]), sc,
             np.ascontiguousarray(self.coils.position.T), np.ascontiguousarray(self.coils.axis.T),
             self.coils.sensitivity / ch.noise, wm, wc, spread, float(u["gate"]), *out)
        x, p = out[0][0] * sc, out[1][0] * np.outer(sc, sc)
        self._state = (x, p)
        return [Estimate(float(t), x, p, True, float(out[4][0]), int(out[5][0]))]

    def run(self, shot: Shot) -> Track:
        """The batch call: the whole shot at once (same as ``magfilter track --method ukf``)."""
        return track(shot, self.cfg, method="ukf")
