"""Posterior Cramér-Rao bounds for the filter and the smoother.

For the process model ``x_{k+1} = F_k x_k + w_k``, ``w_k ~ N(0, Q_k)``
(:mod:`magfilter.models`) and coil voltages with white noise, the
information a measurement brings at sample k is ``H_k^T R_k^-1 H_k``, with
``H_k`` the voltage Jacobian at the true state and ``R_k`` the noise
variances of the channels present.

- **Filter** (Tichavsky, Muravchik and Nehorai 1998): ``J_k0 = P0^-1 + Jz_k0`` and
  ``J_{k+1} = Q^-1 + Jz_{k+1} - Q^-1 F (J_k + F^T Q^-1 F)^-1 F^T Q^-1``;
  the bound on the filter's covariance at k is ``J_k^-1``.
- **Smoother**: the diagonal blocks of the inverse of the full-trajectory
  information matrix, by block elimination (never forming the matrix).

With the channels' DC offsets unknown (:func:`offset_bounds`): each
coil's offset is a constant unknown, with the prior its pre-trigger
measured (the mean of ``n`` quiet samples: ``noise / sqrt(n)``), carried
as extra states that never move (:func:`with_offsets`); the bound is then
that of a record whose offsets no estimator knows better than its data and
its pre-trigger say.

The Jacobian is evaluated on the given true trajectory, so this is the bound
conditional on that trajectory; averaged over shots drawn from the process
model it approaches the unconditional PCRB.  Everything runs in scaled
coordinates (:func:`magfilter.models.state_scale`): the state spans nine
orders of magnitude.
"""

from __future__ import annotations

import numpy as np

from .data import Shot
from .models import state_scale, transitions
from .physics import jacobian_fast

DIFFUSE = 1e4
"""Prior variance (scaled units: a standard deviation of 100 state scales,
10 m in position) at the start of a smoother bound whose prior sits later:
no information there in effect.  (Much larger values lose precision in the
covariance-form recursion: at 1e8 the tests see 6 % errors, at 1e4 1e-9.)"""


def _sym(a: np.ndarray) -> np.ndarray:
    return 0.5 * (a + np.swapaxes(a, -1, -2))


def _inv(a: np.ndarray) -> np.ndarray:
    """Inverse of a symmetric positive-definite matrix via Cholesky."""
    c = np.linalg.cholesky(_sym(a))
    ci = np.linalg.solve(c, np.eye(a.shape[-1]))
    return ci.T @ ci


def filter_bound(f: np.ndarray, q: np.ndarray, jz: np.ndarray, p0: np.ndarray) -> np.ndarray:
    """Tichavsky recursion.

    With a linear transition and additive Gaussian process noise, the
    recursion ``J_{k+1} = D22 - D21 (J_k + D11)^-1 D12`` is, by the matrix
    inversion lemma, ``J_{k+1} = (F J_k^-1 F^T + Q)^-1 + Jz_{k+1}``: that form
    is used, as it never inverts ``Q`` (whose position-velocity blocks are
    ill-conditioned at high sampling rates).

    Parameters
    ----------
    f, q : (N-1, n, n) arrays
        Transition and process noise of each step k -> k+1.
    jz : (N, n, n) array
        Measurement information ``H^T R^-1 H`` at each sample.
    p0 : (n, n) array
        Prior covariance at the first sample (before its measurement).

    Returns
    -------
    (N, n, n) array
        Lower bound on the filtered covariance at each sample.
    """
    return _passes(f, q, jz, p0)[0]


def _passes(f: np.ndarray, q: np.ndarray, jz: np.ndarray, p0: np.ndarray
            ) -> tuple[np.ndarray, np.ndarray]:
    """Forward (filter) bounds and their one-step predictions."""
    n = jz.shape[0]
    filt = np.empty_like(jz)
    pred = np.empty_like(jz)
    pred[0] = p0
    for k in range(n):
        if k:
            pred[k] = _sym(f[k - 1] @ filt[k - 1] @ f[k - 1].T + q[k - 1])
        filt[k] = _inv(_inv(pred[k]) + jz[k])
    return filt, pred


def smoother_bound(f: np.ndarray, q: np.ndarray, jz: np.ndarray, p0: np.ndarray, at: int = 0) -> np.ndarray:
    """Diagonal blocks of the inverse of the full-trajectory information.

    With ``at > 0`` the prior ``p0`` bears on sample ``at`` (as one more
    measurement of the state there) and the first sample has none
    (variance :data:`DIFFUSE`, scaled units).

    The trajectory information is block tridiagonal (diagonal
    ``P0^-1 [k = 0] + Jz_k + Q_{k-1}^-1 + F_k^T Q_k^-1 F_k``, off-diagonal
    ``-F_k^T Q_k^-1``); its inverse's diagonal blocks follow from the forward
    pass of :func:`filter_bound` and the backward pass
    ``S_k = P_k + G_k (S_{k+1} - P^-_{k+1}) G_k^T``, ``G_k = P_k F_k^T (P^-_{k+1})^-1``
    (block elimination of that matrix, never formed; the tests check it
    against the dense inverse).

    Parameters and returns as :func:`filter_bound`; the result bounds the
    smoothed covariance at each sample.
    """
    if at:
        jz = jz.copy()
        jz[at] += _inv(p0)
        p0 = DIFFUSE * np.eye(p0.shape[0])
    filt, pred = _passes(f, q, jz, p0)
    out = np.empty_like(filt)
    out[-1] = filt[-1]
    for k in range(jz.shape[0] - 2, -1, -1):
        g = filt[k] @ f[k].T @ _inv(pred[k + 1])
        out[k] = _sym(filt[k] + g @ (out[k + 1] - pred[k + 1]) @ g.T)
    return out


def fixed_lag_bound(f: np.ndarray, q: np.ndarray, jz: np.ndarray, p0: np.ndarray, lag: int) -> np.ndarray:
    """Bound on a fixed-lag smoother's covariance: at each sample k, the
    smoother bound of the trajectory cut at ``k + lag`` (the data a lag-``lag``
    smoother has), by the backward pass of :func:`smoother_bound` run
    ``lag`` steps back from the filter bound at ``k + lag`` (fewer at the
    record's end, where it is the smoother bound).

    Parameters as :func:`filter_bound`, and ``lag`` (samples).
    """
    filt, pred = _passes(f, q, jz, p0)
    n = jz.shape[0]
    k = np.arange(n)
    end = np.minimum(k + int(lag), n - 1)
    out = filt[end].copy()
    gains = np.empty_like(filt[:-1])
    for j in range(n - 1):
        gains[j] = filt[j] @ f[j].T @ _inv(pred[j + 1])
    for step in range(int(lag) - 1, -1, -1):
        j = k + step
        act = j < end
        jj = j[act]
        g = gains[jj]
        out[act] = _sym(filt[jj] + g @ (out[act] - pred[jj + 1]) @ np.swapaxes(g, 1, 2))
    return out


def shot_information(shot: Shot, q_accel: float, q_dipole: float, truth: np.ndarray | None = None,
                     noise: np.ndarray | None = None, mask: np.ndarray | None = None
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Scaled model terms of a shot for the bounds.

    Parameters
    ----------
    shot : Shot
    q_accel, q_dipole : float
        Process-noise spectral densities.
    truth : (N, 12) array, optional
        The true trajectory (default ``shot.truth``).
    noise : (C,) array, optional
        Channel noise std, V (default ``shot.noise_std``).
    mask : (N, C) bool array, optional
        Channels present at each sample (default: the finite voltages).

    Returns
    -------
    f, q, jz : scaled arrays as :func:`filter_bound` takes
    scale : (12,) array
        Physical covariance = ``scale_i scale_j`` times the scaled one.
    """
    f, q, h, w, scale = _scaled_terms(shot, q_accel, q_dipole, truth, noise, mask)
    return f, q, np.einsum("nci,nc,ncj->nij", h, w, h), scale


def _scaled_terms(shot: Shot, q_accel: float, q_dipole: float, truth: np.ndarray | None,
                  noise: np.ndarray | None, mask: np.ndarray | None) -> tuple:
    """:func:`shot_information`'s terms before the information sum: scaled
    ``f``, ``q``, the scaled Jacobian ``h`` (N, C, 12), the channels'
    weights ``w`` (1/noise^2 where present, else 0) and the scale."""
    truth = shot.truth if truth is None else truth
    noise = shot.noise_std if noise is None else noise
    if truth is None or noise is None:
        raise ValueError("the bound needs the true trajectory and the channel noise")
    mask = np.isfinite(shot.voltage) if mask is None else mask
    scale = state_scale(truth[int(np.argmax(np.linalg.norm(truth[:, 6:9], axis=1)))])
    f, q = transitions(shot.time, q_accel, q_dipole)
    f = f * scale[None, None, :] / scale[None, :, None]
    q = q / np.outer(scale, scale)[None]
    h = jacobian_fast(truth, shot.coils.position, shot.coils.axis, shot.coils.sensitivity) * scale[None, None]
    w = np.where(mask, 1.0 / np.asarray(noise, float)[None] ** 2, 0.0)
    return f, q, h, w, scale


def bounds(shot: Shot, q_accel: float, q_dipole: float, p0: np.ndarray, k0: int = 0,
           truth: np.ndarray | None = None, noise: np.ndarray | None = None,
           mask: np.ndarray | None = None, first: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Filter bound from sample ``k0`` on, smoother bound from ``first`` on.

    Parameters
    ----------
    p0 : (12, 12) array
        Prior covariance at ``k0`` (SI), e.g. the filter's own initial one.
    first : int, optional
        First sample of the smoothed trajectory (default ``k0``).  A smoother
        that reaches back before its prior's sample (the RTS track's backward
        extension) is bounded with the prior entering at ``k0`` as one more
        measurement of the state, and no prior information at ``first``.
    Others as :func:`shot_information`.

    Returns
    -------
    filt, smooth : (N, 12, 12) arrays, SI
        NaN before ``k0`` (filter) and ``first`` (smoother).
    """
    f, q, jz, s = shot_information(shot, q_accel, q_dipole, truth, noise, mask)
    ss = np.outer(s, s)
    p0s = np.asarray(p0, float) / ss
    first = k0 if first is None else int(first)
    n = shot.n_samples
    filt = np.full((n, 12, 12), np.nan)
    smooth = np.full((n, 12, 12), np.nan)
    filt[k0:] = filter_bound(f[k0:], q[k0:], jz[k0:], p0s) * ss
    smooth[first:] = smoother_bound(f[first:], q[first:], jz[first:], p0s, k0 - first) * ss
    return filt, smooth


def with_offsets(f: np.ndarray, q: np.ndarray, jz: np.ndarray, hw: np.ndarray, present: np.ndarray,
                 p0: np.ndarray, offset_var: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The model terms with every channel's constant offset an unknown.

    The state is augmented by ``C`` offsets ``u`` in noise units (the offset
    over its channel's noise), which do not move (``F = I``, no process
    noise), with the prior ``0 +- offset_var`` at the first sample.  A
    measurement's whitened residual is ``z - h(x) - u``, so its information
    on ``(x, u)`` is ``[[Jz, Hw^T], [Hw, D]]``, with ``Hw`` the whitened
    Jacobian and ``D`` the channels present (1 on the diagonal where the
    channel has a sample).  :func:`filter_bound`, :func:`smoother_bound`
    and :func:`fixed_lag_bound` take the result as they are; their leading
    ``n x n`` blocks are the state's bounds with the offsets unknown.

    Parameters
    ----------
    f, q, jz, p0 : as :func:`filter_bound` (n states)
    hw : (N, C, n) array
        Whitened Jacobian (rows divided by the channels' noise), zero where a
        channel has no sample.
    present : (N, C) bool array
        Channels with a sample.
    offset_var : (C,) array
        Prior variance of each offset, in noise units squared (a pre-trigger
        mean of ``n`` samples: ``1 / n``); positive.

    Returns
    -------
    fa, qa, jza, p0a
        The augmented terms, ``n + C`` states.
    """
    nn, c = p0.shape[0], hw.shape[1]
    na = nn + c
    fa = np.zeros((f.shape[0], na, na))
    fa[:, :nn, :nn] = f
    fa[:, nn:, nn:] = np.eye(c)
    qa = np.zeros((q.shape[0], na, na))
    qa[:, :nn, :nn] = q
    ja = np.zeros((jz.shape[0], na, na))
    ja[:, :nn, :nn] = jz
    ja[:, :nn, nn:] = np.swapaxes(hw, 1, 2)
    ja[:, nn:, :nn] = hw
    ja[:, nn:, nn:] = np.asarray(present, float)[:, :, None] * np.eye(c)[None]
    p0a = np.zeros((na, na))
    p0a[:nn, :nn] = p0
    p0a[nn:, nn:] = np.diag(np.asarray(offset_var, float))
    return fa, qa, ja, p0a


def offset_bounds(shot: Shot, q_accel: float, q_dipole: float, offset_std: np.ndarray, first: int = 0,
                  lag: int | None = None, noise: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Data-only bounds (a diffuse prior at ``first``) with the channels'
    offsets unknown, known beforehand to ``offset_std`` (:func:`with_offsets`).

    A filter that takes a pre-trigger's offsets as exact still carries their
    error, the same on every sample: it does not average down as the noise
    does, so on a long 1 % track it is a sizeable part of the error (process-model
    shots started 3.5 m out: ``ukf_updates.md``, session 11).

    Parameters
    ----------
    shot : Shot
        With ``truth`` and ``noise_std`` (or ``noise``).
    q_accel, q_dipole : float
    offset_std : (C,) array
        The offsets' std before the record (V), e.g. a pre-trigger's
        ``Channels.offset_std``; positive.
    first : int
        The bounds' first sample (the diffuse prior's).
    lag : int, optional
        Also the fixed-lag bound of this many samples.
    noise : (C,) array, optional
        Channel noise std, V (default ``shot.noise_std``).

    Returns
    -------
    dict
        ``filter``, ``smoother`` (and ``fixedlag``): (N, 12, 12) arrays, SI,
        NaN before ``first``.
    """
    noise = np.asarray(shot.noise_std if noise is None else noise, float)
    present = np.isfinite(shot.voltage)
    f, q, h, w, s = _scaled_terms(shot, q_accel, q_dipole, None, noise, present)
    jz = np.einsum("nci,nc,ncj->nij", h, w, h)
    hw = h * np.where(present, 1.0 / noise[None], 0.0)[..., None]
    var = (np.asarray(offset_std, float) / noise) ** 2
    fa, qa, ja, p0a = with_offsets(f[first:], q[first:], jz[first:], hw[first:], present[first:],
                                   DIFFUSE * np.eye(12), var)
    ss = np.outer(s, s)
    fns = {"filter": filter_bound, "smoother": smoother_bound}
    if lag is not None:
        fns["fixedlag"] = lambda *a: fixed_lag_bound(*a, int(lag))
    out = {}
    for key, fn in fns.items():
        b = np.full((shot.n_samples, 12, 12), np.nan)
        b[first:] = fn(fa, qa, ja, p0a)[:, :12, :12] * ss
        out[key] = b
    return out
