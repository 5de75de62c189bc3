"""Penetration mechanics from a smoothed track: acceleration with its standard
deviation, and Poncelet's drag law inside the target with the full covariance
of its parameters.

The smoothers' joint posterior
------------------------------
A smoothed track is a Gauss-Markov chain: with the marginal covariances
``P_k`` and backward gains ``J_k``, the cross-covariance of two samples is

    Cov(x_i, x_j) = J_i J_{i+1} ... J_{j-1} P_j         (i < j)

(:class:`Chain`).  For the RTS smoother ``J_k`` is the smoother gain
``G_k = P_k F_k^T (P^-_{k+1})^-1`` from the filter's posterior and prior
covariances (the dynamics are linear), so ``Cov(x_k, x_{k+1}) = G_k P_{k+1|N}``
(:func:`rts_chain`).  For the factor graph the chain comes from the
linearised graph at the solution: its information matrix is block
tridiagonal (motion factors join neighbours only), and a forward block
elimination gives ``S_k``, the information of ``x_k`` given ``x_{k+1}``;
then ``J_k = -S_k^-1 B_k`` and ``P_k = S_k^-1 + J_k P_{k+1} J_k^T``
(:func:`graph_chain`, :func:`information_chain`).

Shot-wide unknowns ``g`` (rts's Gauss-Newton offsets and shape coefficients,
the graph's offsets, gains, drag law and shape) couple every pair of
samples: the chain above is the posterior conditional on them, and the
joint posterior adds ``dx_i/dg sigma (dx_j/dg)^T``, their response and
covariance (:class:`Chain`; rts: :attr:`FilterRun.consider
<magfilter.estimators.filter_kernels.FilterRun>`; the graph: the Schur complement of
the states).  Until session 10 the chains paired the full marginals with
the conditional gains, which is not a covariance: the speeds' joint
covariance that the drag law weights by had eigenvalues down to -15 (m/s)^2
against a diagonal of 1.0 (rts, sand_stop, eight sensors, seed 8, q_dipole
1e8: the fit's intervals collapsed to c0 +- 0.019 m/s^2) and its correlation
down to -0.07 (the graph's drag-law path, sand_poncelet, eight, seed 0);
:func:`gls_fit` now refuses such a matrix (:class:`IndefiniteCovariance`)
instead of clipping its eigenvalues (benchmarks/results/mechanics.md,
session 10).

Acceleration
------------
``a_k`` is the slope of a least-squares line through the smoothed velocities
of the ``2h+1`` samples around ``k`` (a linear functional ``sum w_j v_j``), and
its variance is ``sum_ij w_i w_j Cov(v_i, v_j)`` from the chain.  The half
width ``h`` is chosen per sample by the intersection-of-confidence-intervals
rule (the largest ``h`` of a doubling grid whose 2-sigma interval still meets
those of every smaller ``h``), so it is short at the target planes, where the
deceleration jumps, and long in between.  The rule lets the chosen window's
bias reach about two of its standard deviations (the windows' estimates are
strongly correlated, so their intervals keep meeting), and the chain's
variance does not carry it; so the reported std adds, in quadrature, the
step ``|a_h - a_h'|`` from the next smaller window's estimate ``a_h'`` (an
estimate of how far the longer window has moved, bias and noise): on
sand_stop at 0.1 % noise, where the deceleration changes fastest after the
entry and jumps to zero at rest, the bands' coverage was 85 % without it
(benchmarks/results/mechanics.md, session 9).  Where the chain is not defined (the
RTS track's backward extension before the filter's first sample) the
standard deviation is the Cauchy-Schwarz bound ``sum_j |w_j| sigma_j``, which
holds whatever the correlation.

Drag law
--------
Inside the target the speed is fitted by dv/dt = -(c0 + c2 v^2): generalised
least squares of the smoothed speeds of every sample between the planes,
with their joint covariance ``u_i^T Cov(v_i, v_j) u_j`` (``u`` the direction
of flight), on the solution of the ODE from the entry crossing (parameters
entry speed, c0, c2; the ODE is integrated by RK4).  The parameter
covariance is ``(J^T C^-1 J)^-1``, scaled up by the fit's chi-square per
degree of freedom where that exceeds one (written as ``chi2_dof``).  The law
must be physical, ``c2 >= 0`` and ``c0`` not negative beyond its std
(:func:`physical_law`): where the free fit is not, it is made again with
``c0, c2 >= 0``, a parameter at its bound written as 0 and said so in
``fit_status`` (``"ok (with c0, c2 >= 0: c0 at its bound (0); the free
fit's ...)"``), its std the bounded fit's curvature at the bound (the
parameter's spread were the bound lifted: an interval ``0 +- 1.96 std``
whose negative half is outside the physical region).  A
covariance that is not positive definite (beyond rounding), a law the samples
do not determine (a singular Jacobian, a law that accelerates the projectile,
or samples that begin further from the entry crossing than they span) are
refused: :func:`drag_law` then warns, writes every value of the law (c0, c2,
their stds and correlation, the entry speed, the depth) as NaN and the reason
in ``fit_status`` (``"ok"`` for a fit; the graph, where its drag law is the
motion model and replaces this fit, writes ``"ok (the graph's drag-law
variable)"``).  The
entry speed is the fit's (the law's speed at the entry crossing, which pools
every sample inside); the speed of the last sample in the air before the
entry is kept as ``entry_speed_track``: the benchmark finds it biased where
the filter starts near the entry plane (1 % noise), as the smoother's first
samples are then weakly determined.  The exit speed is that of the first
sample in the air after the exit plane, the deflection is the angle between the velocities there, and a
projectile that does not reach the exit plane gets the law's penetration
depth ``ln(1 + c2 v_e^2 / c0) / (2 c2)`` with its delta-method standard
deviation, and, where the track itself ends at rest (its last valid
sample's velocity within :data:`REST_CHI2` of zero: the rest model's held
state), the track's own depth ``track_depth``: that sample's x from the
entry plane, with its std (:func:`track_depth`).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

from .data import Shot, Track

VEL = slice(3, 6)
H_GRID = (2, 3, 4, 6, 8, 11, 16, 22, 32)
"""Candidate half widths (samples) of the acceleration window."""
ICI_GAMMA = 2.0
"""Width (standard deviations) of the intervals the window rule intersects."""


@dataclass
class Chain:
    """The joint posterior of a smoothed track: a Gauss-Markov chain
    conditional on the shot-wide unknowns, plus their low-rank part.

    With shot-wide unknowns ``g`` (offsets, gains, the drag law's or the
    shape's coefficients) of covariance ``sigma`` and response ``S_k =
    dx_k/dg``, the joint covariance is

        Cov(x_i, x_j) = J_i ... J_{j-1} (P_j - S_j sigma S_j^T) + S_i sigma S_j^T   (i <= j),

    the conditional chain (a Gauss-Markov chain whose marginals are ``P_k -
    S_k sigma S_k^T``) plus the unknowns' part: positive semi-definite
    where every ``P_k - S_k sigma S_k^T - J_k (P_{k+1} - S_{k+1} sigma
    S_{k+1}^T) J_k^T`` is, as for one smoother's own gains and marginals
    (not for one's marginals with another's gains: :func:`with_tail`).
    Without them (``resp`` None) it is ``J_i ... J_{j-1} P_j``.

    Attributes
    ----------
    time : (N,) array, s
    x : (N, w) array
        Posterior means (w = 12, or 15 with the white-jerk model's acceleration).
    p : (N, w, w) array
        Full marginal covariances (with the shot-wide unknowns' part).
    gain : (N-1, w, w) array
        ``J_k``, the conditional chain's backward gains.
    ok : (N,) bool array
        Samples where the chain is defined (one contiguous run); ``gain[k]``
        is meaningful where ``ok[k] and ok[k+1]``.
    resp : (N, w, r) array, optional
        ``S_k``, the response of each sample to the r shot-wide unknowns.
    sigma : (r, r) array, optional
        Their posterior covariance (in the units ``resp`` is per).
    """

    time: np.ndarray
    x: np.ndarray
    p: np.ndarray
    gain: np.ndarray
    ok: np.ndarray
    resp: np.ndarray | None = None
    sigma: np.ndarray | None = None

    def lowrank(self) -> np.ndarray | None:
        """``R_k = S_k L`` with ``sigma = L L^T`` ((N, w, r); None without
        shot-wide unknowns): their part of ``Cov(x_i, x_j)`` is ``R_i R_j^T``."""
        if self.resp is None or self.sigma is None or self.sigma.size == 0:
            return None
        w, vec = np.linalg.eigh(0.5 * (self.sigma + self.sigma.T))
        half = vec * np.sqrt(np.maximum(w, 0.0))
        return np.nan_to_num(self.resp) @ half

    def conditional(self) -> np.ndarray:
        """The conditional chain's marginals ``P_k - S_k sigma S_k^T`` ((N, w, w))."""
        r = self.lowrank()
        return self.p if r is None else self.p - r @ np.swapaxes(r, 1, 2)

    def sub(self, lo: int, hi: int) -> Chain:
        """Samples ``lo .. hi-1``."""
        return Chain(self.time[lo:hi], self.x[lo:hi], self.p[lo:hi], self.gain[lo:hi - 1], self.ok[lo:hi],
                     None if self.resp is None else self.resp[lo:hi], self.sigma)


def rts_chain(run, times: np.ndarray, x: np.ndarray, p: np.ndarray,
              backward: np.ndarray | None = None) -> Chain:
    """The RTS smoother's chain: gains ``G_k = P_k F_k^T (P^-_{k+1})^-1``.

    Parameters
    ----------
    run : magfilter.estimators.filter_kernels.FilterRun
        The filter pass (posterior ``p`` and prior ``p_prior`` covariances).
    times : (N,) array, s
    x, p : (N, 12), (N, 12, 12) arrays
        The smoothed means and covariances.  Where ``run.consider`` is set
        (:func:`magfilter.estimators.trajectory.trajectory_smooth`'s shot-wide
        unknowns: their response ``S`` from the pass's first sample on and
        covariance ``sigma``), ``p`` is ``P + S sigma S^T`` and the chain
        carries the low-rank part (:class:`Chain`): pairing ``p`` with the
        filter's gains alone made the speeds' joint covariance indefinite
        (sand_stop, eight sensors, seed 8, rts with q_dipole 1e8: eigenvalues
        down to -15 (m/s)^2 against a diagonal of 1.0).
    backward : (m, 12, 12) array, optional
        The gains ``J_k`` of the samples ``k0 - m .. k0 - 1`` that the
        filter's backward run filled in before its first sample
        (:func:`magfilter.estimators.trajectory.extend_backward` with ``gains``,
        its ``backward_gain``): the chain then starts at ``k0 - m``.  Without
        them it starts at ``k0``, and a filter that starts inside the target
        or after it (a late start) leaves the drag law no samples
        (:func:`drag_law` returns None).  Not with ``run.consider``: the
        extension's response to the shot-wide unknowns is not known
        (a Gauss-Newton pass covers its samples itself; ValueError).
    """
    from .models import transition

    n = times.shape[0]
    k0 = int(run.k0)
    first = k0 if backward is None else k0 - int(backward.shape[0])
    if backward is not None and getattr(run, "consider", None) is not None:
        raise ValueError("a backward extension's gains with shot-wide unknowns: its response to them is not known")
    gain = np.full((max(n - 1, 0), 12, 12), np.nan)
    if backward is not None:
        gain[first:k0] = backward
    for k in range(k0, n - 1):
        f = transition(float(times[k + 1] - times[k]))
        pp = run.p_prior[k + 1]
        sc = np.sqrt(np.abs(np.diag(pp))) + 1e-300
        # G^T = (P^-)^-1 F P, solved in the prior's own scale
        gt = np.linalg.solve(pp / np.outer(sc, sc), (f @ run.p[k]) / sc[:, None]) / sc[:, None]
        gain[k] = gt.T
    ok = np.zeros(n, bool)
    ok[first:] = True
    ok &= np.all(np.isfinite(x), axis=1)
    resp, sigma = None, None
    if getattr(run, "consider", None) is not None:
        # the Gauss-Newton pass's shot-wide unknowns (offsets, shape): their
        # response from the pass's first sample and their covariance; ``p``
        # holds their part, the filter's gains do not
        r, sigma = run.consider
        resp = np.zeros((n, 12, r.shape[-1]))
        resp[n - r.shape[0]:] = r
    return Chain(np.asarray(times, float), x, p, gain, ok, resp, sigma)


def with_tail(chain: Chain, tail: Chain, end: int, stop: int) -> Chain:
    """``chain`` (samples before ``end``) continued by ``tail`` from ``end``
    to ``stop``: the track spliced after the signal's cut (the graph's or
    rts's passes' up to it, the first RTS pass's from it on;
    :func:`magfilter.estimators.graph.after_signal_tail`,
    :func:`magfilter.estimators.trajectory.after_signal`).

    The two sides are two posteriors, and neither gives their joint: the
    junction is independent (``gain[end - 1] = 0``, no shot-wide response
    in the tail; also ``gain[stop - 1]`` where ``chain`` goes on after
    ``stop``), so the spliced joint is the chains' product, positive
    semi-definite where each is.  Joining them through the RTS gain
    ``G_{end-1}`` instead is a covariance only where the conditional
    marginal at ``end - 1`` exceeds ``G P_end G^T``, which holds for the
    RTS pass's own marginal and not for the graph's tighter one (sand_target
    late 1 % seed 0, true offsets: the (x_202, x_203) correlation matrix's
    least eigenvalue -0.187); shrinking ``G`` until it holds would make that
    difference singular, i.e. claim one combination of the two samples
    known exactly.  Independence drops their positive correlation: the
    variance of a difference across the junction (a speed change) comes out
    wider, of a sum narrower.  Taking rts's passes' gains for the first
    pass's marginals in the tail was indefinite too (same shot: the
    speeds' correlation down to -0.971, the mechanics refused).

    Parameters
    ----------
    chain : Chain
        The track's chain up to ``end`` (its marginals and gains are kept
        before ``end``).
    tail : Chain
        The first RTS pass's chain (:func:`rts_chain`, no shot-wide
        unknowns), its marginals and gains taken from ``end`` to ``stop``.
    end, stop : int
        The tail's first sample and the sample after its last
        (``0 < end < stop``).

    Returns
    -------
    Chain
    """
    if tail.resp is not None:
        raise ValueError("the tail's chain carries shot-wide unknowns: its marginals are not the track's")
    p, gain, ok = chain.p.copy(), chain.gain.copy(), chain.ok.copy()
    p[end:stop] = tail.p[end:stop]
    gain[end:stop - 1] = tail.gain[end:stop - 1]
    gain[end - 1] = 0.0                 # the junction: independent (see above)
    if stop - 1 < gain.shape[0]:
        gain[stop - 1] = 0.0            # and where the chain goes on after the tail (rts's rest cut)
    ok[end:stop] = tail.ok[end:stop]
    resp = None if chain.resp is None else chain.resp.copy()
    if resp is not None:
        resp[end:stop] = 0.0             # the RTS pass has no response to the track's shot-wide unknowns
    return Chain(chain.time, chain.x, p, gain, ok, resp, chain.sigma)


def _forward_elimination(diag: np.ndarray, off: np.ndarray) -> np.ndarray:
    """``S_k^-1``: the inverse information of ``x_k`` given ``x_{k+1}`` after
    eliminating ``x_0 .. x_{k-1}`` (block-tridiagonal information, diagonal
    blocks ``D_k``, upper blocks ``B_k``), (M, d, d)."""
    m = diag.shape[0]
    s_inv = np.empty_like(diag)
    s = diag[0]
    for k in range(m):
        if k > 0:
            s = diag[k] - off[k - 1].T @ s_inv[k - 1] @ off[k - 1]
        s = 0.5 * (s + s.T)
        s_inv[k] = np.linalg.inv(s)
    return s_inv


def information_chain(diag: np.ndarray, off: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Marginals and backward gains of a Gaussian with block-tridiagonal
    information matrix (diagonal blocks ``D_k``, upper blocks ``B_k = L_{k,k+1}``).

    Parameters
    ----------
    diag : (M, d, d) array
    off : (M-1, d, d) array

    Returns
    -------
    p : (M, d, d) array, marginal covariances
    gain : (M-1, d, d) array, ``J_k`` with ``Cov(x_k, x_{k+1}) = J_k P_{k+1}``
    """
    m, d = diag.shape[0], diag.shape[1]
    s_inv = _forward_elimination(diag, off)
    p = np.empty_like(diag)
    gain = np.empty((max(m - 1, 0), d, d))
    p[m - 1] = s_inv[m - 1]
    for k in range(m - 2, -1, -1):
        gain[k] = -s_inv[k] @ off[k]
        pk = s_inv[k] + gain[k] @ p[k + 1] @ gain[k].T
        p[k] = 0.5 * (pk + pk.T)
    return p, gain


def information_solve(diag: np.ndarray, off: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """Solve ``L y = rhs`` for the block-tridiagonal information ``L`` of
    :func:`information_chain` (block Thomas: forward elimination, back
    substitution with its gains).

    Parameters
    ----------
    diag, off : as for :func:`information_chain`
    rhs : (M, d, r) array

    Returns
    -------
    (M, d, r) array
    """
    m = diag.shape[0]
    s_inv = _forward_elimination(diag, off)
    y = np.empty_like(rhs, dtype=float)
    y[0] = rhs[0]
    for k in range(1, m):
        y[k] = rhs[k] - off[k - 1].T @ (s_inv[k - 1] @ y[k - 1])
    out = np.empty_like(y)
    out[m - 1] = s_inv[m - 1] @ y[m - 1]
    for k in range(m - 2, -1, -1):
        out[k] = s_inv[k] @ (y[k] - off[k] @ out[k + 1])
    return out


def graph_chain(lin, key_of, first: int, last: int, scale: np.ndarray, times: np.ndarray,
                x: np.ndarray, dims: dict | None = None, aux_of=None) -> Chain:
    """The factor graph's joint posterior from its linearisation at the solution.

    The states' information ``L`` is block tridiagonal (motion factors join
    neighbours only): its chain (:func:`information_chain`) is the states'
    posterior conditional on the shot-wide variables ``g`` (every variable
    that is not a state: offsets, gains, the drag law's or the shape's
    coefficients).  With their coupling ``B`` (states x g) and information
    ``G`` the full posterior adds their part (:class:`Chain`): the
    response ``S = -L^-1 B`` (:func:`information_solve`) and their marginal
    covariance ``sigma = (G - B^T L^-1 B)^-1``, the Schur complement's
    inverse, so that ``Cov(x) = L^-1 + S sigma S^T`` exactly (the marginals
    equal the graph's own).

    Parameters
    ----------
    lin : gtsam.GaussianFactorGraph
        The linearised graph (whitened Jacobian factors, scaled states).
    key_of : callable int -> key
        The key of sample k's state.
    first, last : int
        Samples ``first .. last-1`` are the graph's variables.
    scale : (N, 12) array
        Each sample's state scale (``x_k = scale_k * s_k``).
    times : (N,) array; x : (N, 12) array
    dims : dict key -> int, optional
        Dimensions of the variables that are not states (default 12 for all).
    aux_of : callable int -> key, optional
        The key of a 3-vector that belongs to sample k's block (the white-jerk
        model's acceleration): the chain's samples are then ``[x_k, a_k]``
        (15 wide; ``scale`` and ``x`` are then (N, 15)).
    """
    n = times.shape[0]
    m = last - first
    d = 12 + (3 if aux_of is not None else 0)
    index = {int(key_of(k)): (k - first, 0) for k in range(first, last)}
    if aux_of is not None:
        index.update({int(aux_of(k)): (k - first, 12) for k in range(first, last)})
    factors = [lin.at(i) for i in range(lin.size())]
    factors = [f for f in factors if f is not None]
    glob: dict = {}                     # shot-wide variable -> (column, dim)
    ng = 0
    for f in factors:
        for key in f.keys():  # noqa: SIM118 (a gtsam factor, not a dict)
            kk = int(key)
            if kk not in index and kk not in glob:
                dim = int((dims or {}).get(kk, 12))
                glob[kk] = (ng, dim)
                ng += dim
    diag = np.zeros((m, d, d))
    off = np.zeros((max(m - 1, 0), d, d))
    coup = np.zeros((m, d, ng))
    ginfo = np.zeros((ng, ng))
    for f in factors:
        a, _ = f.jacobian()
        blocks, gblocks, pos = [], [], 0
        for key in f.keys():  # noqa: SIM118
            kk = int(key)
            dim = glob[kk][1] if kk in glob else int((dims or {}).get(kk, 12))
            if kk in index:
                blocks.append((*index[kk], a[:, pos:pos + dim]))
            else:
                gblocks.append((glob[kk][0], a[:, pos:pos + dim]))
            pos += dim
        for j1, o1, a1 in blocks:
            w1 = a1.shape[1]
            for j2, o2, a2 in blocks:
                w2 = a2.shape[1]
                if j1 == j2:
                    diag[j1, o1:o1 + w1, o2:o2 + w2] += a1.T @ a2
                elif j2 == j1 + 1:
                    off[j1, o1:o1 + w1, o2:o2 + w2] += a1.T @ a2
            for c2, ag in gblocks:
                coup[j1, o1:o1 + w1, c2:c2 + ag.shape[1]] += a1.T @ ag
        for c1, ag1 in gblocks:
            for c2, ag2 in gblocks:
                ginfo[c1:c1 + ag1.shape[1], c2:c2 + ag2.shape[1]] += ag1.T @ ag2
    ps, gs = information_chain(diag, off)
    sc = scale[first:last]
    p = np.full((n, d, d), np.nan)
    gain = np.full((max(n - 1, 0), d, d), np.nan)
    resp, sigma = None, None
    if ng:
        s_resp = -information_solve(diag, off, coup)                        # (m, d, g), scaled
        schur = ginfo + np.einsum("mdg,mdh->gh", coup, s_resp)
        schur = 0.5 * (schur + schur.T)
        gs_d = np.sqrt(np.abs(np.diag(schur)))
        gs_d = np.where(gs_d > 0, gs_d, 1.0)
        sigma = np.linalg.inv(schur / np.outer(gs_d, gs_d)) / np.outer(gs_d, gs_d)
        sigma = 0.5 * (sigma + sigma.T)
        ps = ps + s_resp @ sigma @ np.swapaxes(s_resp, 1, 2)
        resp = np.zeros((n, d, ng))
        resp[first:last] = s_resp * sc[:, :, None]
    p[first:last] = ps * sc[:, :, None] * sc[:, None, :]
    gain[first:last - 1] = gs * sc[:-1, :, None] / sc[1:, None, :]
    ok = np.zeros(n, bool)
    ok[first:last] = True
    return Chain(np.asarray(times, float), x, p, gain, ok, resp, sigma)


def lag_covariances(chain: Chain, max_lag: int, sl: slice = VEL) -> np.ndarray:
    """``C[L, i] = Cov(x_i[sl], x_{i+L}[sl])`` for lags ``0 .. max_lag``
    (the conditional chain's part and the shot-wide unknowns', :class:`Chain`).

    Returns
    -------
    (max_lag+1, N, d, d) array, NaN where ``i + L`` is beyond the record or the
    chain is not defined at both ends
    """
    n = chain.time.shape[0]
    d = sl.stop - sl.start
    out = np.full((max_lag + 1, n, d, d), np.nan)
    w = chain.p.shape[-1]
    r = chain.lowrank()
    pc = chain.conditional()
    rs = None if r is None else r[:, sl, :]
    phi = np.broadcast_to(np.eye(w), (n, w, w)).copy()
    out[0] = chain.p[:, sl, sl]
    okrun = chain.ok.copy()
    for lag in range(1, max_lag + 1):
        if lag >= n:
            break
        phi = phi[: n - lag] @ chain.gain[lag - 1: n - 1]
        okrun = okrun[: n - lag] & chain.ok[lag:]
        c = phi[:, sl, :] @ pc[lag:, :, sl]
        if rs is not None:
            c = c + rs[: n - lag] @ np.swapaxes(rs[lag:], 1, 2)
        out[lag, : n - lag] = np.where(okrun[:, None, None], c, np.nan)
    out[0][~chain.ok] = np.nan
    return out


def _segments(valid: np.ndarray, x: np.ndarray, planes: tuple = ()) -> np.ndarray:
    """(N,) labels: runs of valid samples, split where the track crosses a
    target plane (the acceleration jumps there); -1 where not valid."""
    lab = np.zeros(valid.size, int)
    for plane in planes:
        if plane is not None:
            lab += np.nan_to_num(x[:, 0], nan=-np.inf) > plane
    run = np.cumsum(np.r_[True, (lab[1:] != lab[:-1]) | (valid[1:] != valid[:-1])])
    return np.where(valid, run, -1)


def _slope_weights(t: np.ndarray, h: int, seg: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Weights of the derivative at ``t_k`` of a local quadratic through the
    samples of ``k-h .. k+h`` in k's segment (the least-squares slope where
    the window is symmetric).

    Returns
    -------
    w : (N, 2h+1) array, 1/s, weights on samples ``lo_k .. lo_k + 2h``
    lo : (N,) int array, the windows' first samples
    ok : (N,) bool array, where a window of at least 4 samples exists
    """
    n = t.size
    k = np.arange(n)
    starts = np.r_[0, np.flatnonzero(seg[1:] != seg[:-1]) + 1]
    first = np.repeat(starts, np.diff(np.r_[starts, n]))
    last = np.repeat(np.r_[starts[1:] - 1, n - 1], np.diff(np.r_[starts, n]))
    lo = np.maximum(k - h, first)
    hi = np.minimum(k + h, last)
    idx = lo[:, None] + np.arange(2 * h + 1)[None]
    inwin = idx <= hi[:, None]
    tau = (t[np.clip(idx, 0, n - 1)] - t[:, None]) / max(h * float(np.median(np.diff(t))), 1e-300)
    xm = np.stack([np.ones_like(tau), tau, tau * tau], axis=2) * inwin[:, :, None]
    ok = (hi - lo + 1 >= 4) & (seg >= 0)
    xtx = np.einsum("nwi,nwj->nij", xm, xm) + np.where(ok, 0.0, 1.0)[:, None, None] * np.eye(3)
    coef = np.linalg.solve(xtx, np.swapaxes(xm, 1, 2))          # (N, 3, W)
    w = coef[:, 1, :] / max(h * float(np.median(np.diff(t))), 1e-300)
    return np.where(ok[:, None], w, 0.0), lo, ok


def windowed_acceleration(chain: Chain, h: int, cv: np.ndarray | None = None,
                          valid: np.ndarray | None = None, seg: np.ndarray | None = None
                          ) -> tuple[np.ndarray, np.ndarray]:
    """Acceleration (derivative of a local quadratic through the velocities
    of ``k-h .. k+h``, kept inside k's segment) and its std.

    Parameters
    ----------
    chain : Chain
    h : int
        Half width, samples.
    cv : array, optional
        :func:`lag_covariances` up to lag ``2h`` (computed when omitted).
    valid : (N,) bool array, optional
        Samples whose velocity may be used (default: finite means).
    seg : (N,) int array, optional
        Segment labels (:func:`_segments`); windows never cross a label
        change (default: the runs of valid samples).

    Returns
    -------
    a, a_std : (N, 3) arrays, m/s^2; NaN where no window of 4 samples fits.
    The std is exact where the chain covers the window and the
    Cauchy-Schwarz bound elsewhere.
    """
    n = chain.time.shape[0]
    v = chain.x[:, VEL]
    valid = np.all(np.isfinite(chain.x), axis=1) if valid is None else valid
    seg = _segments(valid, chain.x) if seg is None else seg
    cv = lag_covariances(chain, 2 * h) if cv is None else cv
    w, lo, ok = _slope_weights(chain.time, h, seg)
    idx = np.clip(lo[:, None] + np.arange(2 * h + 1)[None], 0, n - 1)
    a = np.einsum("nj,njc->nc", w, np.nan_to_num(v[idx]))
    var = np.zeros((n, 3))
    exact = np.ones(n, bool)
    for i in range(2 * h + 1):
        for j in range(i, 2 * h + 1):
            use = (w[:, i] != 0) & (w[:, j] != 0)
            if not use.any():
                continue
            cc = np.einsum("ncc->nc", cv[j - i][idx[:, i]])
            exact &= ~use | np.all(np.isfinite(cc), axis=1)
            term = w[:, i, None] * w[:, j, None] * cc
            var += np.where(use[:, None], np.nan_to_num(term), 0.0) * (1.0 if i == j else 2.0)
    sig = np.sqrt(np.maximum(np.einsum("ncc->nc", chain.p[:, VEL, VEL]), 0.0))
    bound = np.einsum("nj,njc->nc", np.abs(w), np.nan_to_num(sig[idx]))
    std = np.where(exact[:, None], np.sqrt(np.maximum(var, 0.0)), bound)
    a[~ok] = np.nan
    std[~ok] = np.nan
    return a, std


def acceleration(chain: Chain, valid: np.ndarray, planes: tuple = (), grid: tuple = H_GRID,
                 gamma: float = ICI_GAMMA) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Acceleration with its std at every valid sample, the window chosen per
    sample by the intersection-of-confidence-intervals rule (module docstring).

    Returns
    -------
    a, a_std : (N, 3) arrays, m/s^2 (NaN where not valid); ``a_std`` is the
        chosen window's std and its step from the next smaller window's
        estimate, added in quadrature
    h : (N,) int array, the half width used (0 where not valid)
    """
    n = chain.time.shape[0]
    cv = lag_covariances(chain, 2 * max(grid))
    seg = _segments(valid, chain.x, planes)
    lo = np.full((n, 3), -np.inf)
    hi = np.full((n, 3), np.inf)
    a_out = np.full((n, 3), np.nan)
    s_out = np.full((n, 3), np.nan)
    h_out = np.zeros(n, int)
    step = np.zeros((n, 3))
    prev = np.full((n, 3), np.nan)
    alive = np.ones(n, bool)
    for h in grid:
        a, s = windowed_acceleration(chain, h, cv, valid, seg)
        have = np.all(np.isfinite(a), axis=1) & np.all(np.isfinite(s), axis=1)
        lo2 = np.maximum(lo, a - gamma * s)
        hi2 = np.minimum(hi, a + gamma * s)
        meets = np.all(lo2 <= hi2, axis=1)
        take = alive & have & (meets | (h_out == 0))
        a_out[take], s_out[take], h_out[take] = a[take], s[take], h
        # the window's move from the next smaller one: its bias, carried by the std
        step[take] = np.where(np.isfinite(prev[take]), np.abs(a[take] - prev[take]), 0.0)
        prev = np.where(have[:, None], a, prev)
        alive &= have & meets
        lo, hi = np.where(alive[:, None], lo2, lo), np.where(alive[:, None], hi2, hi)
    s_out = np.sqrt(s_out ** 2 + step ** 2)
    # the first and last few valid samples, where no window fits: the nearest
    # estimate, its std doubled (a conservative extrapolation)
    good = np.flatnonzero(h_out > 0)
    miss = np.flatnonzero(valid & (h_out == 0))
    if good.size and miss.size:
        pos = np.clip(np.searchsorted(good, miss), 1, good.size - 1) if good.size > 1 else np.zeros(miss.size, int)
        left, right = good[np.maximum(pos - 1, 0)], good[pos]
        near = np.where(np.abs(left - miss) <= np.abs(right - miss), left, right)
        a_out[miss], s_out[miss], h_out[miss] = a_out[near], 2.0 * s_out[near], -1
    a_out[~valid], s_out[~valid] = np.nan, np.nan
    return a_out, s_out, h_out


# --------------------------------------------------------------------------
# the drag law


def poncelet_speed(t: np.ndarray, t0: float, v0: float, c0: float, c2: float, substeps: int = 4) -> np.ndarray:
    """Speed at times ``t >= t0`` under dv/dt = -(c0 + c2 v^2) from ``v0`` at ``t0``
    (RK4 over the sample intervals; at rest once the speed reaches zero).

    A law that accelerates the projectile (``c0 + c2 v^2 < 0``, a trial
    parameter of a fit) can leave every finite speed in finite time: from
    there on the speed is ``inf``.

    Returns
    -------
    (len(t),) array, m/s
    """
    t = np.asarray(t, float)
    out = np.empty_like(t)
    v, tc = float(v0), float(t0)
    a0, a2 = float(c0), float(c2)        # Python floats: an overflow is inf, not a warning
    f = lambda s: -(a0 + a2 * s * s)  # noqa: E731
    for i, ti in enumerate(t):
        h = float(ti - tc) / substeps
        for _ in range(substeps if ti > tc else 0):
            if v <= 0.0 or not v < np.inf:
                break
            k1 = f(v)
            k2 = f(v + 0.5 * h * k1)
            k3 = f(v + 0.5 * h * k2)
            k4 = f(v + h * k3)
            v = v + h * (k1 + 2 * k2 + 2 * k3 + k4) / 6.0
            if v != v:                   # inf - inf on the way to the blow-up
                v = np.inf
        v = max(v, 0.0)
        tc = ti
        out[i] = v
    return out


PD_TOLERANCE = 1e-9
"""Smallest eigenvalue of the speeds' correlation matrix, relative to the
largest, that :func:`gls_fit` treats as rounding (it adds that much to the
diagonal); below ``-PD_TOLERANCE`` the matrix is refused."""


LAW_RCOND = 1e-10
"""Smallest ratio of the least and greatest singular value of the fit's
whitened Jacobian (in units of the parameters' magnitudes) that
:func:`gls_fit` accepts: below it ``(v0, c0, c2)`` are not determined by the
samples (the linearised covariance is then singular to double precision)."""


class RefusedFit(ValueError):
    """The drag law cannot be fitted to these speeds: :func:`drag_law`
    reports no values (NaN) and says why in ``fit_status``."""


class IndefiniteCovariance(RefusedFit):
    """The speeds' joint covariance handed to :func:`gls_fit` is not positive
    semi-definite: an error in its assembly, not something to clip."""


class UndeterminedLaw(RefusedFit):
    """The samples do not determine the law: the fit's Jacobian is singular
    (:data:`LAW_RCOND`), or the law found accelerates the projectile."""


class AcceleratingLaw(UndeterminedLaw):
    """The law found accelerates the projectile (at the entry speed or the
    slowest speed fitted): not physical, so :func:`drag_law` fits again with
    ``c0, c2 >= 0``."""


def _correlation_cholesky(cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Lower Cholesky factor of the correlation matrix of ``cov`` and the
    standard deviations.  A joint posterior covariance cannot be indefinite:
    a matrix whose smallest eigenvalue is below ``-PD_TOLERANCE`` of its
    largest is refused (:class:`IndefiniteCovariance`), not clipped to
    the nearest positive definite one (which made near-singular weights and
    near-zero intervals: benchmarks/results/mechanics.md, session 10); within
    the tolerance it gets that jitter on the diagonal.
    """
    sc = np.sqrt(np.diag(cov))
    if not (np.all(np.isfinite(cov)) and np.all(sc > 0)):
        raise IndefiniteCovariance("the speeds' covariance has non-finite or non-positive variances")
    corr = cov / np.outer(sc, sc)
    corr = 0.5 * (corr + corr.T)
    try:
        return np.linalg.cholesky(corr), sc
    except np.linalg.LinAlgError:
        pass
    w = np.linalg.eigvalsh(corr)
    if w[0] < -PD_TOLERANCE * w[-1]:
        raise IndefiniteCovariance(f"the speeds' correlation matrix is indefinite (eigenvalues {w[0]:.3g} .. "
                                   f"{w[-1]:.3g}): its assembly from the chain is wrong")
    return np.linalg.cholesky(corr + 2 * PD_TOLERANCE * w[-1] * np.eye(len(sc))), sc


def gls_fit(t: np.ndarray, s: np.ndarray, cov: np.ndarray, t0: float, theta0: np.ndarray, nonneg: bool = False
            ) -> tuple[np.ndarray, np.ndarray, float]:
    """Generalised least squares of speeds on the Poncelet law.

    Parameters
    ----------
    t, s : (M,) arrays, the samples' times (s) and speeds (m/s)
    cov : (M, M) array, the speeds' joint covariance
    t0 : float, the reference time (entry)
    theta0 : (3,) array, starting ``(v0, c0, c2)``
    nonneg : bool
        Constrain ``c0, c2 >= 0`` (a bounded trust-region solve; the
        covariance is then the curvature's at the solution, a bound's
        included): :func:`drag_law` where the free fit is not physical
        (:func:`physical_law`).

    Returns
    -------
    theta : (3,) array ``(v0, c0, c2)``
    cov_theta : (3, 3) array, ``(J^T C^-1 J)^-1`` (not inflated)
    chi2 : float, the whitened residual's sum of squares at the solution

    Raises
    ------
    IndefiniteCovariance
        Where ``cov`` is not a covariance (:func:`_correlation_cholesky`).
    UndeterminedLaw
        Where the samples do not determine ``(v0, c0, c2)``: the whitened
        Jacobian at the solution is singular (:data:`LAW_RCOND`), or the
        law found accelerates the projectile at the entry speed or at the
        slowest speed fitted.  (Before session 11 the covariance was the
        pseudo-inverse from the solver's returned Jacobian, without a check:
        c0 +- 4e-5 m/s^2 on afrl_projectile, seed 13, 1 %, where central
        differences at the solution give +- 5e5.)

    Notes
    -----
    A trial law that accelerates the projectile without bound (its speed
    ``inf``, :func:`poncelet_speed`) is given the finite speed ten times the
    fastest sample's, so the step is rejected: the least-squares solver
    cannot take non-finite residuals (the fit of that shot raised "array must
    not contain infs or NaNs").
    """
    from scipy.linalg import solve_triangular
    from scipy.optimize import least_squares

    lo, sc = _correlation_cholesky(cov)
    unit = np.array([max(abs(theta0[0]), 1.0), max(abs(theta0[1]), 1e3), max(abs(theta0[2]), 1e-2)])
    ceiling = 10.0 * max(float(np.max(np.abs(s))), abs(float(theta0[0])))

    def white(r: np.ndarray) -> np.ndarray:
        return solve_triangular(lo, r / sc, lower=True)

    def res(q: np.ndarray) -> np.ndarray:
        th = q * unit
        pred = poncelet_speed(t, t0, th[0], th[1], th[2])
        return white(np.minimum(np.nan_to_num(pred, nan=ceiling, posinf=ceiling), ceiling) - s)

    if nonneg:
        q0 = np.r_[theta0[0], max(theta0[1], 0.0), max(theta0[2], 0.0)] / unit
        sol = least_squares(res, q0, method="trf", x_scale="jac", bounds=([-np.inf, 0.0, 0.0], np.inf))
    else:
        sol = least_squares(res, theta0 / unit, method="lm", x_scale="jac")
    theta = sol.x * unit
    # the whitened Jacobian at the solution by central differences (the
    # solver's returned one gave c0 +- 4e-5 m/s^2 where these give +- 5e5:
    # afrl_projectile, seed 13, 1 %), in units of the parameters'
    # magnitudes, where its singular values say whether the samples
    # determine them
    mag = np.maximum(np.abs(theta), [1.0, 1e3, 1e-2])
    jw = np.empty((t.size, 3))
    for i in range(3):
        e = np.zeros(3)
        e[i] = 1e-6 * mag[i]
        jw[:, i] = (res((theta + e) / unit) - res((theta - e) / unit)) / 2e-6
    sv, vt = np.linalg.svd(jw, full_matrices=False)[1:]
    if not (np.all(np.isfinite(sv)) and sv[-1] > LAW_RCOND * sv[0]):
        raise UndeterminedLaw(f"the samples do not determine (v0, c0, c2): the fit's scaled singular values "
                              f"{sv[0]:.3g} .. {sv[-1]:.3g} (ratio below {LAW_RCOND:g})")
    v_slow = float(np.min(s))
    if not (theta[1] + theta[2] * theta[0] ** 2 > 0 and theta[1] + theta[2] * v_slow ** 2 > 0):
        raise AcceleratingLaw(f"the law found (c0 = {theta[1]:.4g} m/s^2, c2 = {theta[2]:.4g} 1/m) "
                              f"accelerates the projectile between {v_slow:.4g} and {theta[0]:.4g} m/s")
    cov_theta = (vt.T / sv ** 2) @ vt * np.outer(mag, mag)
    return theta, cov_theta, float(sol.fun @ sol.fun)


def crossings(x: np.ndarray, valid: np.ndarray, plane: float) -> np.ndarray:
    """Samples ``k`` (both ``k`` and ``k + 1`` valid) after which the track's
    ``x`` crosses ``x = plane`` going forward."""
    return np.flatnonzero(valid[:-1] & valid[1:] & (x[:-1] <= plane) & (x[1:] > plane))


REST_CHI2 = 11.34
"""The chi-square (3 degrees of freedom, 99 %) below which a smoothed
velocity is consistent with rest (:func:`rest_start`)."""


def rest_start(x: np.ndarray, p: np.ndarray, valid: np.ndarray, entry_x: float | None, exit_x: float | None
               ) -> int | None:
    """The first sample after the entry crossing where a track that does not
    cross the exit plane is at rest: its velocity within :data:`REST_CHI2` of
    zero (``v^T P_vv^-1 v``), None where there is no such sample (or no
    target).

    A magnet at rest induces no voltage in a B-dot coil: from here on the
    record is noise, which a smoother fits by moving the unobserved position
    and moment (benchmarks/results/mechanics.md, session 12).

    Parameters
    ----------
    x : (N, 12) array, p : (N, 12, 12) array
        The smoothed track and its covariances.
    valid : (N,) bool array
    entry_x, exit_x : float or None
        The target planes.
    """
    if entry_x is None or exit_x is None:
        return None
    ok = valid & np.all(np.isfinite(x), axis=1) & np.all(np.isfinite(p[:, VEL, VEL]), axis=(1, 2))
    if crossings(x[:, 0], ok, exit_x).size:
        return None
    ent = crossings(x[:, 0], ok, entry_x)
    if ent.size == 0:
        return None
    cand = np.flatnonzero(ok & (np.arange(x.shape[0]) > ent[0]))
    if cand.size == 0:
        return None
    for k in cand:
        # a sample whose velocity block is not positive definite (a smoother's symmetrised
        # covariance need not be) says nothing about rest: it is passed over, never taken as one
        try:
            low = np.linalg.cholesky(p[k][VEL, VEL])
        except np.linalg.LinAlgError:
            continue
        w = np.linalg.solve(low, x[k, VEL])
        if float(w @ w) < REST_CHI2:
            return int(k)
    return None


def crossing(chain: Chain, valid: np.ndarray, plane: float, side: str) -> dict | None:
    """The sample in the air next to the first crossing of ``x = plane``: the
    last one before it (``side='before'``, the entry) or the first one after
    it (``'after'``, the exit).  Outside the target the drag is negligible, so
    its speed and velocity are those at the plane, with the variance of that
    sample (no crossing-time term: the speed is constant in the air)."""
    x = chain.x
    idx = crossings(x[:, 0], valid, plane)
    if idx.size == 0:
        return None
    k = int(idx[0]) + (1 if side == "after" else 0)
    v = x[k, VEL]
    sp = float(np.linalg.norm(v))
    u = v / sp
    var = float(u @ chain.p[k][VEL, VEL] @ u)
    tau = (plane - x[int(idx[0]), 0]) / max(x[int(idx[0]), 3], 1e-300)
    return {"k": k, "time": float(chain.time[int(idx[0])] + tau), "speed": sp,
            "speed_std": float(np.sqrt(max(var, 0.0))), "velocity": v}


def _cross_cov(chain: Chain, i: int, j: int) -> np.ndarray:
    """Cov(x_i, x_j), i <= j, from the chain (NaN if it does not cover both)."""
    w = chain.p.shape[-1]
    if not (chain.ok[i] and chain.ok[j] and np.all(chain.ok[i:j + 1])):
        return np.full((w, w), np.nan)
    if i == j:
        return chain.p[i]
    phi = np.eye(w)
    for k in range(i, j):
        phi = phi @ chain.gain[k]
    r = chain.lowrank()
    if r is None:
        return phi @ chain.p[j]
    return phi @ (chain.p[j] - r[j] @ r[j].T) + r[i] @ r[j].T


def deflection(chain: Chain, ent: dict, ext: dict) -> tuple[float, float]:
    """Angle (deg) between the velocities at entry and exit and its std; near
    zero (below three spreads) the std is the RMS of the perpendicular spread."""
    a, b = ent["velocity"], ext["velocity"]
    na, nb = np.linalg.norm(a), np.linalg.norm(b)
    ua, ub = a / na, b / nb
    c = float(np.clip(ua @ ub, -1.0, 1.0))
    ang = float(np.arccos(c))
    ki, kj = ent["k"], ext["k"]
    cab = _cross_cov(chain, ki, kj)[VEL, VEL]
    pa, pb = chain.p[ki][VEL, VEL], chain.p[kj][VEL, VEL]
    if not np.all(np.isfinite(cab)):
        cab = np.zeros((3, 3))          # no chain: independence (wider, positive correlation)
    joint = np.block([[pa, cab], [cab.T, pb]])
    s = np.sqrt(max(1.0 - c * c, 1e-300))
    g = np.r_[-(ub - c * ua) / (na * s), -(ua - c * ub) / (nb * s)]
    std = float(np.sqrt(max(g @ joint @ g, 0.0)))
    # the relative direction's spread: Var(b/|b| - a/|a|) perpendicular to the flight
    proj = np.eye(3) - np.outer(ua, ua)
    jd = np.hstack([-proj / na, proj / nb])
    rms = float(np.sqrt(max(np.trace(jd @ joint @ jd.T), 0.0)))
    if ang < 3.0 * rms:
        std = rms
    return float(np.degrees(ang)), float(np.degrees(std))


def penetration_depth(theta: np.ndarray, cov_theta: np.ndarray) -> tuple[float, float]:
    """Depth (m) at which the law stops a projectile entering at ``v0``:
    ``ln(1 + c2 v0^2 / c0) / (2 c2)`` (``v0^2 / (2 c0)`` for ``c2 = 0``), and
    its delta-method std; NaN where ``c0 <= 0`` (the law never stops it)."""
    v0, c0, c2 = theta

    def depth(th: np.ndarray) -> float:
        v, a, b = th
        if not a > 0:
            return np.nan
        if abs(b) < 1e-12:
            return v * v / (2 * a)
        return float(np.log1p(b * v * v / a) / (2 * b))

    d = depth(theta)
    if not np.isfinite(d):
        return np.nan, np.nan
    g = np.empty(3)
    for i in range(3):
        e = np.zeros(3)
        e[i] = 1e-6 * max(abs(theta[i]), 1e-3)
        g[i] = (depth(theta + e) - depth(theta - e)) / (2 * e[i])
    return d, float(np.sqrt(max(g @ cov_theta @ g, 0.0)))


LAW_MIN_SAMPLES = 8
"""The fewest samples inside the target the drag law is fitted on (the
chain's first contiguous run)."""


BOUND_TOLERANCE = 1e-6
"""A bounded fit's c0 or c2 within this many of its stds of 0 is at its
bound: written as exactly 0 and said so (:func:`drag_law`'s
``fit_status``; a bounded solve stops a hair inside, c0 = 1.1e-09 +- 9.1e+04)."""


def physical_law(c0: float, c0_std: float, c2: float) -> bool:
    """Whether a fitted Poncelet law is physical: ``c2 >= 0`` and ``c0`` not
    negative beyond its std (a granular bed's static resistance cannot pull
    the projectile forward; a small negative c0 within its std is the fit's
    noise about zero).  The one rule :func:`drag_law` applies (and through
    it the graph's drag-law start)."""
    return bool(c2 >= 0.0 and c0 + c0_std >= 0.0)


@dataclass(frozen=True)
class LawFacts:
    """The physical-law rule's facts, returned beside :func:`drag_law`'s
    dict (in memory only: not ``/mechanics`` attrs).

    Attributes
    ----------
    bounded : tuple of str
        The names of the parameters at their bound (``()`` unless the
        bounded fit was made and reported).
    free_fit : dict or None
        The free fit's ``c0``, ``c0_std``, ``c2``, ``c2_std`` and
        ``accelerating`` (the reason where it accelerates the projectile,
        its values then NaN; ``""`` otherwise) where the rule replaced it,
        else None.
    """

    bounded: tuple[str, ...] = ()
    free_fit: dict | None = None


def free_fit_text(free_fit: dict) -> str:
    """Why the rule replaced the free fit, from :func:`drag_law`'s
    ``free_fit`` (:class:`LawFacts`): ``"the free fit's c0 = ... +- ..., c2
    = ... +- ... is not physical"`` or ``"the free fit is not physical:
    <why it accelerates the projectile>"``."""
    f = free_fit
    if f["accelerating"]:
        return f"the free fit is not physical: {f['accelerating']}"
    return (f"the free fit's c0 = {f['c0']:.4g} +- {f['c0_std']:.2g}, c2 = {f['c2']:.4g} +- {f['c2_std']:.2g} "
            "is not physical")


def bound_text(bounded: tuple[str, ...], free_fit: dict) -> str:
    """The rule's text from :func:`drag_law`'s ``bounded`` and ``free_fit``
    (:class:`LawFacts`): ``"with c0, c2 >= 0: c0 at its bound (0); the free
    fit's c0 = ... +- ..., c2 = ... +- ... is not physical"``, the body of a
    bounded law's ``fit_status`` and of the graph's drag start's text."""
    return "with c0, c2 >= 0: " + "; ".join([f"{name} at its bound (0)" for name in bounded]
                                             + [free_fit_text(free_fit)])


def drag_law(chain: Chain, acc: np.ndarray, valid: np.ndarray, entry_x: float, exit_x: float,
             physical: bool = True) -> tuple[dict, LawFacts] | None:
    """Poncelet's law over the samples between the planes (module docstring),
    physical (:func:`physical_law`): where the free fit is not (or the law
    it finds accelerates the projectile, :class:`AcceleratingLaw`), the fit
    again with ``c0, c2 >= 0`` (:func:`gls_fit`'s ``nonneg``), a parameter
    at its bound written as 0 (:data:`BOUND_TOLERANCE`) with the bounded
    fit's curvature std; where that fails too, refused.  ``physical=False``:
    the free fit as it is (the law before session 18; the benchmarks'
    before / after on the same track).

    Returns
    -------
    law : dict
        The ``/mechanics`` attrs (CONTRACT.md additions) plus
        ``fit_status`` (``"ok"``; ``"ok (with c0, c2 >= 0: c0 at its bound
        (0); the free fit's c0 = ... +- ..., c2 = ... +- ... is not
        physical)"`` for the bounded fit; or ``"refused: <why>"`` with every
        value of the law NaN: :class:`RefusedFit`), ``entry_speed_track``
        (and ``_std``), ``samples``, ``chi2_dof``, ``stopped_inside``,
        ``penetration_depth`` and ``penetration_depth_std``.
    facts : LawFacts
        The rule's facts (not written to ``/mechanics``).

    None instead of the pair when the track does not cross the entry plane
    or has fewer than 8 samples inside.
    """
    ent = crossing(chain, valid, entry_x, "before")
    if ent is None:
        return None
    ext = crossing(chain, valid, exit_x, "after")
    x = chain.x
    sp = np.linalg.norm(x[:, VEL], axis=1)
    inside = valid & chain.ok & (x[:, 0] > entry_x) & (x[:, 0] < exit_x) & (chain.time > ent["time"])
    if ext is not None:
        inside &= chain.time < ext["time"]
    # a projectile coming to rest: keep the samples whose speed is determined
    ssd = np.sqrt(np.maximum(np.einsum("ni,nij,nj->n", x[:, VEL] / np.maximum(sp, 1e-300)[:, None],
                                       chain.p[:, VEL, VEL], x[:, VEL] / np.maximum(sp, 1e-300)[:, None]), 0.0))
    inside &= sp > 5.0 * ssd
    idx = np.flatnonzero(inside)
    if idx.size:
        idx = idx[: np.argmax(np.r_[np.diff(idx) > 1, True]) + 1]       # the first contiguous run
    if idx.size < LAW_MIN_SAMPLES:
        return None
    m = idx.size
    cv = lag_covariances(chain.sub(int(idx[0]), int(idx[-1]) + 1), m - 1)
    u = x[idx, VEL] / sp[idx, None]
    cov = np.empty((m, m))
    for lag in range(m):
        c = np.einsum("ic,icd,id->i", u[: m - lag], cv[lag, : m - lag], u[lag:])
        cov[np.arange(m - lag), np.arange(lag, m)] = c
        cov[np.arange(lag, m), np.arange(m - lag)] = c
    # start: a straight line through the decelerations, -a = c0 + c2 v^2;
    # where that law would accelerate the projectile (at the entry speed or
    # the slowest speed fitted: a narrow speed range separates c0 from c2
    # badly), the line with c0, c2 >= 0, which decelerates at every speed
    aa = -np.einsum("ic,ic->i", u, np.nan_to_num(acc[idx]))
    design = np.c_[np.ones(m), sp[idx] ** 2]
    c0s, c2s = np.linalg.lstsq(design, aa, rcond=None)[0]
    if not np.isfinite(c2s):
        c0s, c2s = 0.0, 0.0
    if not (c0s + c2s * ent["speed"] ** 2 > 0 and c0s + c2s * np.min(sp[idx]) ** 2 > 0):
        from scipy.optimize import nnls

        c0s, c2s = nnls(design, aa)[0]
    # the law's entry speed is its value at the entry crossing: refused where
    # the fitted samples begin further from it than they span (the chain
    # starts deep inside: afrl_projectile, seed 13, 1 %, the graph's RTS
    # track from x = 0.14 m in a bed from -0.45 m: 0.9 ms to the first
    # sample, 0.56 ms of samples; its fit was v0 561 +- 7 m/s for 760)
    gap, span = float(chain.time[idx[0]] - ent["time"]), float(chain.time[idx[-1]] - chain.time[idx[0]])
    dof = max(m - 3, 1)

    def fit(nonneg: bool) -> tuple[np.ndarray, np.ndarray, float]:
        # the covariance scaled up by the fit's chi2/dof where above one
        th, ct, c2_ = gls_fit(chain.time[idx], sp[idx], cov, ent["time"], np.array([ent["speed"], c0s, c2s]),
                              nonneg=nonneg)
        return th, ct * max(1.0, c2_ / dof), c2_

    status, bounded, free = "ok", (), None
    try:
        if gap > span:
            raise UndeterminedLaw(f"the fitted samples begin {1e3 * gap:.3g} ms after the entry crossing and span "
                                  f"{1e3 * span:.3g} ms: the entry speed would be extrapolated")
        try:
            theta, cth, chi2 = fit(False)
            sd = np.sqrt(np.maximum(np.diag(cth), 0.0))
            if physical and not physical_law(theta[1], sd[1], theta[2]):
                # not physical (c2 < 0, or c0 negative beyond its std: sand_target
                # late 1 % all, seed 0, the graph's start c0 = 2.9e5, c2 = -0.424;
                # afrl_projectile 25-35 kHz, c0 -1.5e5 .. -2.1e5 +- 0.6e5 .. 0.9e5)
                free = {"c0": float(theta[1]), "c0_std": float(sd[1]), "c2": float(theta[2]),
                        "c2_std": float(sd[2]), "accelerating": ""}
        except AcceleratingLaw as err:
            if not physical:
                raise
            # (afrl_projectile 35 kHz 1 % seed 2: c0 = -4.4e5, c2 = 1.67)
            free = {"c0": np.nan, "c0_std": np.nan, "c2": np.nan, "c2_std": np.nan, "accelerating": str(err)}
        if free is not None:
            # the fit again with c0, c2 >= 0
            try:
                theta, cth, chi2 = fit(True)
            except RefusedFit as err:
                raise type(err)(f"{free_fit_text(free)}; with c0, c2 >= 0: {err}") from None
            sd = np.sqrt(np.maximum(np.diag(cth), 0.0))
            for i, name in ((1, "c0"), (2, "c2")):
                if theta[i] <= BOUND_TOLERANCE * max(sd[i], 1e-300):
                    theta[i] = 0.0
                    bounded += (name,)
            status = f"ok ({bound_text(bounded, free)})"
    except RefusedFit as err:
        # no law to report: every value of it NaN (not the start, which looked
        # like an estimate), and the reason in fit_status
        warnings.warn(f"drag law refused: {err}", RuntimeWarning, stacklevel=2)
        theta, cth, chi2 = np.full(3, np.nan), np.full((3, 3), np.nan), np.nan
        status = f"refused: {err}"
    sd = np.sqrt(np.maximum(np.diag(cth), 0.0))
    out = {"model": "poncelet", "fit_status": status, "c0": float(theta[1]), "c0_std": float(sd[1]),
           "c2": float(theta[2]), "c2_std": float(sd[2]), "c0_c2_corr": float(cth[1, 2] / max(sd[1] * sd[2], 1e-300)),
           "entry_speed": float(theta[0]), "entry_speed_std": float(sd[0]),
           "entry_speed_track": ent["speed"], "entry_speed_track_std": ent["speed_std"],
           "samples": int(m), "chi2_dof": float(chi2 / dof), "stopped_inside": int(ext is None)}
    fitted = status.startswith("ok")
    if ext is not None:
        out.update({"exit_speed": ext["speed"], "exit_speed_std": ext["speed_std"]})
        out["deflection"], out["deflection_std"] = deflection(chain, ent, ext)
        out["penetration_depth"], out["penetration_depth_std"] = np.nan, np.nan
    else:
        out.update({"exit_speed": np.nan, "exit_speed_std": np.nan, "deflection": np.nan, "deflection_std": np.nan})
        out["penetration_depth"], out["penetration_depth_std"] = (penetration_depth(theta, cth) if fitted
                                                                  else (np.nan, np.nan))
    return out, LawFacts(bounded if fitted else (), free)


def track_depth(track: Track, entry_x: float) -> tuple[float, float]:
    """The track's own penetration depth: the x of its last valid sample from
    the entry plane and that coordinate's std, where the track ends at rest
    (the sample's velocity within :data:`REST_CHI2` of zero, ``v^T P_vv^-1
    v``: the state the rest model holds, ``[ukf] smoother_rest = "hold"``);
    (NaN, NaN) where it ends moving (a record or signal cut short) or has no
    valid sample.

    Parameters
    ----------
    track : Track
        The written track (its state and covariance).
    entry_x : float
        The entry plane.

    Returns
    -------
    depth : float
        m: the last valid sample's x minus ``entry_x``.
    std : float
        m: that sample's x std, ``sqrt(P_xx)``.

    Both are NaN where the track has no valid sample, where the last valid
    sample's velocity covariance is not positive definite, where its
    velocity is not consistent with rest (``v^T P_vv^-1 v >= REST_CHI2``)
    or where it is not past the entry plane.
    """
    idx = np.flatnonzero(track.valid)
    if idx.size == 0:
        return np.nan, np.nan
    k = int(idx[-1])
    x, p = track.state[k], track.covariance[k]
    try:
        low = np.linalg.cholesky(p[VEL, VEL])
    except np.linalg.LinAlgError:
        return np.nan, np.nan
    w = np.linalg.solve(low, x[VEL])
    if not (float(w @ w) < REST_CHI2 and x[0] > entry_x):
        return np.nan, np.nan
    return float(x[0] - entry_x), float(np.sqrt(max(p[0, 0], 0.0)))


def attach(track: Track, shot: Shot, chain: Chain,
           acc: tuple[np.ndarray, np.ndarray] | None = None, note: str | None = None) -> Track:
    """Fill ``track.acceleration``, ``acceleration_std`` and (when the shot has
    both target planes) ``track.mechanics`` (:func:`drag_law`'s dict, with
    :func:`track_depth` as ``track_depth`` and ``track_depth_std``, NaN
    unless the track stops inside); the window rule is recorded in
    ``track.info`` as ``auto_acceleration_window``.  ``acc``: the estimator's
    own acceleration and std, (N, 3) each (the graph's white-jerk model, or
    its drag law inside the target), used instead of differentiating the
    velocities; ``note`` then says where it came from (default: the
    white-jerk model's acceleration variables)."""
    valid = track.valid
    if acc is not None:
        a, s = np.where(valid[:, None], acc[0], np.nan), np.where(valid[:, None], acc[1], np.nan)
        track.info["auto_acceleration_window"] = note or "none: the estimator's acceleration variables (white-jerk model)"
    else:
        a, s, h = acceleration(chain, valid, (shot.entry_x, shot.exit_x))
        used = h[valid & (h > 0)]
        track.info["auto_acceleration_window"] = (
            f"ICI rule, half width {int(used.min()) if used.size else 0}-{int(used.max()) if used.size else 0} "
            f"samples (median {int(np.median(used)) if used.size else 0})")
    track.acceleration, track.acceleration_std = a, s
    if shot.entry_x is not None and shot.exit_x is not None:
        got = drag_law(chain, a, valid, shot.entry_x, shot.exit_x)
        if got is not None:
            mech = got[0]
            mech["track_depth"], mech["track_depth_std"] = (track_depth(track, shot.entry_x)
                                                            if mech["stopped_inside"] else (np.nan, np.nan))
            track.mechanics = mech
    return track
