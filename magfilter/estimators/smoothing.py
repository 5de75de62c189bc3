"""The linear smoother recursions over a stored filter pass (:class:`~.filter_kernels.FilterRun`): the
Rauch-Tung-Striebel smoother, its covariances and gains, the fixed-lag smoother (and the batch start's
window within its lag), and the smoothed trajectory's response to shot-level parameters.

Used by ``rts`` (:mod:`magfilter.estimators.ukf`) and ``fixedlag`` (:mod:`magfilter.estimators.graph`).
"""

from __future__ import annotations

import numpy as np

from ..models import transition, transitions
from .filter_kernels import FilterRun


def rts_smooth(run: FilterRun, times: np.ndarray, q_accel: float, q_dipole: float,
               gains: np.ndarray | None = None, covariance: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
    """Rauch-Tung-Striebel smoother over a stored filter run, with each
    step's own F and Q (non-uniform time axes); ``gains`` the run's
    :func:`rts_gains`, when the caller has them already.  Without
    ``covariance`` only the mean is smoothed (the two recursions are
    independent: :func:`rts_covariance` gives the other, the same numbers).

    Returns
    -------
    x : (N, 12) array, p : (N, 12, 12) array or None
        NaN before the run's first sample.
    """
    k0 = run.k0
    n = times.shape[0]
    xs = run.x.copy()
    g = rts_gains(run, times, q_accel, q_dipole) if gains is None else gains
    for k in range(n - 2, k0 - 1, -1):
        xs[k] = run.x[k] + g[k - k0] @ (xs[k + 1] - run.x_prior[k + 1])
    return xs, (rts_covariance(run, g) if covariance else None)


def rts_covariance(run: FilterRun, gains: np.ndarray) -> np.ndarray:
    """The RTS smoother's covariances over a filter run.

    Parameters
    ----------
    run : FilterRun
        The stored filter run (its ``p`` and ``p_prior`` from ``k0`` on).
    gains : (N-1-k0, 12, 12) array
        Its :func:`rts_gains`.

    Returns
    -------
    (N, 12, 12) array
        Symmetrised smoothed covariances; NaN before the run's first sample.
    """
    k0 = run.k0
    ps = run.p.copy()
    for k in range(run.p.shape[0] - 2, k0 - 1, -1):
        gain = gains[k - k0]
        pk = run.p[k] + gain @ (ps[k + 1] - run.p_prior[k + 1]) @ gain.T
        ps[k] = 0.5 * (pk + pk.T)
    return ps


def rts_gains(run: FilterRun, times: np.ndarray, q_accel: float, q_dipole: float) -> np.ndarray:
    """RTS gains ``G_k = P_k F_k^T (P^-_{k+1})^-1`` of a filter run, samples
    ``k0 .. N-2`` ((N-1-k0, 12, 12); the solve is scaled by the prior's
    deviations), for :func:`rts_smooth` and :func:`fixed_lag_smooth`.
    Where some prior covariance is singular (seen on a noise-free finite
    body, in the batch start's solves) the gains there are the
    pseudo-inverse's; where it is not finite (or the pseudo-inverse fails)
    they are NaN, so the smoothed trajectory is not finite there and the
    caller's solve fails as a solve, not with numpy's LinAlgError (seen on
    tumbling, noise-free with offsets, in the batch start's offsets solve:
    the shot was refused)."""
    k0 = run.k0
    fs, _ = transitions(times[k0:], q_accel, q_dipole)
    pp = run.p_prior[k0 + 1:]
    sc = np.sqrt(np.abs(np.einsum("nii->ni", pp))) + 1e-300
    ppn = pp / (sc[:, :, None] * sc[:, None, :])
    rhs = np.einsum("nij,nkj->nik", fs, run.p[k0:-1]) / sc[:, :, None]
    try:
        g = np.linalg.solve(ppn, rhs)
    except np.linalg.LinAlgError:
        g = np.full_like(rhs, np.nan)
        for i in np.flatnonzero(np.all(np.isfinite(ppn), axis=(1, 2)) & np.all(np.isfinite(rhs), axis=(1, 2))):
            try:
                g[i] = np.linalg.solve(ppn[i], rhs[i])
            except np.linalg.LinAlgError:
                try:
                    g[i] = np.linalg.pinv(ppn[i], hermitian=True) @ rhs[i]
                except np.linalg.LinAlgError:
                    pass
    return np.swapaxes(g / sc[:, :, None], 1, 2)


def parameter_response(run: FilterRun, times: np.ndarray, q_accel: float, q_dipole: float, jac: np.ndarray,
                       weight: np.ndarray, columns: np.ndarray, gains: np.ndarray | None = None) -> np.ndarray:
    """The smoothed trajectory's response to shot-level parameters of the
    measurement model, by one linear pass over a filter run.

    About a fixed linearisation (every update of ``run`` an iterated EKF
    update of one Gauss-Newton step from its ``linearise_at`` state, ungated
    on the channels it used) the filter and its RTS smoother are linear in
    the measurements: the update is ``x = x- + K (z - h - H (x- - x_l))``
    with ``K = P H^T R^-1`` (``P`` the run's posterior covariance), whose
    gain does not depend on ``z``.  A parameter ``theta_j`` entering the
    whitened model voltages with the Jacobian column ``J_j = dh/dtheta_j``
    moves them as ``z`` lowered by ``J_j`` would, so its response
    ``S_j = dX/dtheta_j`` is the same recursion run on ``-J_j`` from a zero
    prior: forward ``D_k = D-_k + K_k (-J_jk - H_k D-_k)``,
    ``D-_(k+1) = F_k D_k``, then back ``S_k = D_k + G_k (S_(k+1) - D-_(k+1))``
    with the run's RTS gains; all P columns at once.

    Parameters
    ----------
    run : FilterRun
        The pass (SI), from its first sample ``run.k0``.
    times : (N,) array
    q_accel, q_dipole : float
    jac : (M, C, 12) array
        ``dh/dx`` at the linearisation, samples ``k0 ..`` (M = N - k0)
        (:func:`measurement_jacobians`).
    weight : (M, C) array
        ``R^-1`` of each channel the run used (0 where it did not: missing,
        masked or gated).
    columns : (M, C, P) array
        The parameters' Jacobian columns ``dh/dtheta`` (whitened voltages).
    gains : array, optional
        The run's :func:`rts_gains`.

    Returns
    -------
    (M, 12, P) array
        ``dX/dtheta`` of the smoothed states (SI).
    """
    k0 = run.k0
    m, _, npar = columns.shape
    g = rts_gains(run, times, q_accel, q_dipole) if gains is None else gains
    fs, _ = transitions(times[k0:], q_accel, q_dipole)
    gain = np.einsum("nij,ncj->nic", run.p[k0:], jac * weight[..., None])
    post = np.empty((m, 12, npar))
    prior = np.zeros((m, 12, npar))
    for k in range(m):
        if k:
            prior[k] = fs[k - 1] @ post[k - 1]
        post[k] = prior[k] - gain[k] @ (columns[k] + jac[k] @ prior[k])
    out = post.copy()
    for k in range(m - 2, -1, -1):
        out[k] = post[k] + g[k] @ (out[k + 1] - prior[k + 1])
    return out


def fixed_lag_smooth(run: FilterRun, times: np.ndarray, q_accel: float, q_dipole: float,
                     lag: int, consider: tuple[np.ndarray, np.ndarray] | None = None
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Fixed-lag smoothing over a filter run: each sample's estimate from the
    data up to ``lag`` samples after it (fewer at the record's end), by the
    RTS recursion run back ``lag`` steps from the filtered estimate there
    (the process model is linear, so this is the exact fixed-lag smoother of
    the filter's linearisation), for all samples at once.  The ``lag``
    samples before the run's first one come from its batch start's window
    (``run.lead``, conditioned on the samples up to ``k0 - 1``), when it has one,
    each then given the filter's samples up to its lag through the window's RTS
    gains (:func:`lead_fixed_lag`).

    With ``consider`` (:func:`consider_path`: the filter's sensitivities
    ``S_k`` to the offsets' error and its variances ``sigma``), the smoothed
    estimates' sensitivities follow the same recursion, ``S^s_k = S_k +
    G_k (S^s_(k+1) - F_k S_k)``, and ``S^s sigma S^s^T`` is added to their
    covariances: the offsets' error is the same on every sample, so the
    smoother does not average it down as it does the white noise.

    Returns
    -------
    x : (N, 12) array, p : (N, 12, 12) array
        NaN before the run's first sample.
    """
    k0 = run.k0
    n = times.shape[0]
    m = n - k0
    x, p, xp, pp = run.x[k0:], run.p[k0:], run.x_prior[k0:], run.p_prior[k0:]
    g = rts_gains(run, times, q_accel, q_dipole)
    k = np.arange(m)
    end = np.minimum(k + int(lag), m - 1)
    xs, ps = x[end].copy(), p[end].copy()
    if consider is not None:
        sf, sig2 = consider
        fsf = transitions(times[k0:], q_accel, q_dipole)[0] @ sf[:-1]     # F_k S_k (k -> k + 1), once a sample
        ss = sf[end].copy()
    for step in range(int(lag) - 1, -1, -1):
        j = k + step
        act = j < end
        if not act.any():
            continue
        jj = j[act]
        gj = g[jj]
        xs[act] = x[jj] + np.einsum("nij,nj->ni", gj, xs[act] - xp[jj + 1])
        d = ps[act] - pp[jj + 1]
        pk = p[jj] + gj @ d @ np.swapaxes(gj, 1, 2)
        ps[act] = 0.5 * (pk + np.swapaxes(pk, 1, 2))
        if consider is not None:
            ss[act] = sf[jj] + gj @ (ss[act] - fsf[jj])
    if consider is not None:
        add = (ss * sig2[None, None, :]) @ np.swapaxes(ss, 1, 2)
        ps = ps + 0.5 * (add + np.swapaxes(add, 1, 2))
    out_x = np.full((n, 12), np.nan)
    out_p = np.full((n, 12, 12), np.nan)
    out_x[k0:], out_p[k0:] = xs, ps
    if run.lead is not None:
        # before the filter's first sample: the batch start's window trajectory, conditioned on the
        # samples up to k0 - 1, where that is within the lag
        first, xl, pl = run.lead[:3]
        a = max(first, k0 - 1 - int(lag))
        out_x[a:k0], out_p[a:k0] = xl[a - first:], pl[a - first:]
        if len(run.lead) > 3 and run.lead[3] is not None:
            # and the filter's samples up to each one's lag, carried back through the window
            lead_fixed_lag(run, times, q_accel, q_dipole, int(lag), g, out_x, out_p, a)
    return out_x, out_p


def window_gains(run: FilterRun | None, times: np.ndarray, q_accel: float, q_dipole: float, lo: int
                 ) -> np.ndarray | None:
    """RTS gains of a batch start's last Gauss-Newton pass over its window,
    samples ``lo .. end - 1`` ((end - lo, 12, 12)), for :func:`lead_fixed_lag`;
    None where the pass is not at hand or a gain is not finite.  The gains
    are the uninflated pass's, while the start's covariances are scaled by
    ``max(1, chi2 / dof)``: the carried-back estimates are exact only where
    the fit's reduced chi-square is at most 1 (review 14, finding 15)."""
    if run is None or run.k0 > lo:
        return None
    g = rts_gains(run, times, q_accel, q_dipole)[lo - run.k0:]
    return g.copy() if np.all(np.isfinite(g)) else None


def lead_fixed_lag(run: FilterRun, times: np.ndarray, q_accel: float, q_dipole: float, lag: int, g: np.ndarray,
                   out_x: np.ndarray, out_p: np.ndarray, a: int) -> None:
    """The fixed-lag estimates of the batch start's window samples ``a ..
    k0 - 1`` (in place in ``out_x``, ``out_p``): sample ``j`` gets the data
    up to ``j + lag``, as every other sample does, not only the window's
    (up to ``k0 - 1``).

    With ``e = j + lag >= k0``, the filter's estimate at ``k0`` given the
    samples up to ``e`` (the RTS recursion from ``e`` back to ``k0``) moves
    the window's end by ``d_(k0-1) = G (x_(k0|e) - x^-_k0)``, ``G =
    P_(k0-1) F^T (P^-_k0)^-1`` (the window's covariance at its end, the
    filter's prior at ``k0``: the start's prediction of it), and the
    window's samples by ``d_i = G_i d_(i+1)`` with the window's own RTS
    gains ``G_i`` (:func:`window_gains`); the covariances by ``G (P_(k0|e) -
    P^-_k0) G^T``, carried back the same way: the RTS recursion of a
    smoothed trajectory that more data reach.  The offsets' consider term
    is not carried into the window (as before).
    """
    k0 = run.k0
    n = times.shape[0]
    first, xl, pl, wg = run.lead
    if wg.shape[0] != k0 - 1 - first:
        return
    f_end = transition(float(times[k0] - times[k0 - 1]))
    pp0 = run.p_prior[k0]
    try:
        g_end = np.linalg.solve(pp0, f_end @ pl[-1]).T
    except np.linalg.LinAlgError:
        return
    for j in range(max(a, k0 - lag), k0):
        e = min(j + lag, n - 1)
        xs, ps = run.x[e].copy(), run.p[e].copy()
        for i in range(e - 1, k0 - 1, -1):
            gi = g[i - k0]
            xs = run.x[i] + gi @ (xs - run.x_prior[i + 1])
            ps = run.p[i] + gi @ (ps - run.p_prior[i + 1]) @ gi.T
        dx = g_end @ (xs - run.x_prior[k0])
        dp = g_end @ (ps - pp0) @ g_end.T
        for i in range(k0 - 2, j - 1, -1):
            gi = wg[i - first]
            dx = gi @ dx
            dp = gi @ dp @ gi.T
        pj = out_p[j] + dp
        out_x[j] = out_x[j] + dx
        out_p[j] = 0.5 * (pj + pj.T)
