"""The drag law's covariance under the measurement noise alone (session 17;
benchmarks/mechanics.py's ``--law-covariance noise``, its default): a
measurement, not a library option.

The library's drag law (:func:`magfilter.mechanics.drag_law`) weighs the
smoothed speeds by the smoother's joint posterior ``C`` and reports
``(J^T C^-1 J)^-1`` inflated by the fit's chi2/dof where above one.  That
posterior also carries the process noise (the white acceleration the
smoother needs to follow a deceleration of 1e5 m/s^2, the moment's random
walk), which a simulated path does not have: it follows its law exactly.
Here the errors' covariance ``C_n`` is the measurement noise's (and the
filter's prior's) alone, formed from the RTS pass's filter covariances and
gains, which :func:`rts_chain` keeps on the chain once installed
(:class:`NoiseChain`), and the law's covariance is the sandwich about it.

**Where it is honest.**  ``C_n`` is the error covariance only where the
path itself follows the motion model without process noise, i.e. where the
projectile follows the law exactly (the simulator's shots); a real record's
path does not (the bed is not uniform, the body yaws), and its residuals
then hold what ``C_n`` leaves out.  What would guard a real record is the
inflation by the fit's chi2/dof under ``C_n`` where above one (it is
applied here: :func:`drag_law`), not ``C_n`` itself.  Known wrong on
sand_stop at 0.1 %: the held position's std under the noise alone
(:func:`noise_marginal`) is 1.0-4.1x *wider* than its posterior, which
``C_n <= P`` forbids (the recursion's linear identities do not hold
there); benchmarks/results/mechanics.md, Session 17.

Measured (benchmarks/results/mechanics.md, Session 17, the same 70 rts
shots of sand_stop and sand_poncelet): under ``C_n`` the fit's chi2/dof has
median 0.96-1.00 where the posterior's is 0.10-0.21 at 1 % (the process
noise is what the residuals lack), but at 1 % the stds of c0, c2, the entry
speed and the law's depth move by -10 .. +5 % only, the depths' z RMS stays
below 1 and c0, c2 on sand_poncelet eight under-cover more (z RMS 1.63 ->
1.77); at 0.1 % the law's depth narrows by 24-38 % (z RMS 0.35-0.44 ->
0.56-0.59) while the held position's std widens up to 4x.  So the library
keeps the posterior's.

:func:`install` replaces ``magfilter.mechanics.drag_law`` and ``attach``
(module attributes: the estimators import them at call time) by versions
that take these covariances where the chain has them, with the keys
``law_covariance``, ``chi2_dof_noise`` and ``track_depth_covariance`` that
say which, and ``rts_chain`` and ``with_tail`` by versions whose chains
keep what they are formed from (:class:`NoiseChain`); :func:`uninstall`
puts the library's back.  Moved here from ``magfilter/mechanics.py``
(s17depth's ``LAW_COVARIANCE = "noise"``) by s17dlmend, same arithmetic;
the chain's fields too (session 19: the library's chain no longer fills them).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from magfilter import mechanics as mech
from magfilter.data import Shot, Track
from magfilter.models import transition

_LIBRARY = {"drag_law": mech.drag_law, "attach": mech.attach, "rts_chain": mech.rts_chain,
            "with_tail": mech.with_tail}


@dataclasses.dataclass
class NoiseChain(mech.Chain):
    """A :class:`magfilter.mechanics.Chain` with what the estimates' error
    covariance under the measurement noise alone is formed from (the
    installed :func:`rts_chain`, :func:`with_tail`).

    Attributes
    ----------
    noise : tuple, optional
        ``(p_filter, p_prior, gain, k0)`` of the RTS pass the chain comes
        from (its filter's posterior and prior covariances, its own smoother
        gains and first sample).
    noise_ok : (N,) bool array, optional
        Samples whose estimate is that pass's (False where another pass's
        samples were spliced in: :func:`with_tail`).
    """

    noise: tuple | None = None
    noise_ok: np.ndarray | None = None


def _chain_fields(chain: mech.Chain) -> dict:
    """The library chain's fields of ``chain``, by name."""
    return {f.name: getattr(chain, f.name) for f in dataclasses.fields(mech.Chain)}


def rts_chain(run, times: np.ndarray, x: np.ndarray, p: np.ndarray, backward: np.ndarray | None = None) -> NoiseChain:
    """:func:`magfilter.mechanics.rts_chain` keeping the RTS pass's filter
    covariances, its gains and first sample (``noise``) and the samples from
    that first sample on where the chain is defined (``noise_ok``)."""
    chain = _LIBRARY["rts_chain"](run, times, x, p, backward)
    k0 = int(run.k0)
    noise_ok = np.zeros(chain.ok.shape[0], bool)
    noise_ok[k0:] = chain.ok[k0:]
    return NoiseChain(**_chain_fields(chain), noise=(run.p, run.p_prior, chain.gain, k0), noise_ok=noise_ok)


def with_tail(chain: mech.Chain, tail: mech.Chain, end: int, stop: int) -> mech.Chain:
    """:func:`magfilter.mechanics.with_tail`, keeping ``chain``'s ``noise``
    (a :class:`NoiseChain`) with the samples from ``end`` on not its pass's
    (the tail's estimates are another pass's)."""
    out = _LIBRARY["with_tail"](chain, tail, end, stop)
    if getattr(chain, "noise_ok", None) is None:
        return out
    noise_ok = chain.noise_ok.copy()
    noise_ok[end:] = False
    return NoiseChain(**_chain_fields(out), noise=chain.noise, noise_ok=noise_ok)


def covers(chain: mech.Chain, lo: int, hi: int) -> bool:
    """Whether :func:`noise_covariance` covers samples ``lo .. hi`` (both
    included): the chain has its RTS pass's filter covariances (a
    :class:`NoiseChain`) and these samples are that pass's (not spliced in
    by :func:`with_tail`)."""
    if getattr(chain, "noise", None) is None or getattr(chain, "noise_ok", None) is None:
        return False
    return bool(lo >= int(chain.noise[3]) and np.all(chain.noise_ok[lo:hi + 1]))


def _scaled_solve(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a^-1 b`` for a covariance ``a``, solved in its own diagonal scale."""
    sc = np.sqrt(np.abs(np.diag(a))) + 1e-300
    return np.linalg.solve(a / np.outer(sc, sc), b / sc[:, None]) / sc[:, None]


def _noise_parts(chain: mech.Chain, lo: int, hi: int) -> tuple[dict, dict, dict, dict, dict]:
    """:func:`noise_covariance`'s recursions over samples ``lo .. hi``:
    ``I - G_k F_k``, ``(A_{k+1} F_k)^T``, ``Pa_k``, ``T_k`` and ``N_k``
    (dicts by sample)."""
    pf, pp, gain, k0 = chain.noise
    n = chain.time.shape[0]
    w = pf.shape[-1]
    eye = np.eye(w)
    t = chain.time
    fs = {k: transition(float(t[k + 1] - t[k])) for k in range(k0, n - 1)}
    amat, umat = {}, {}
    for k in range(k0 + 1, n):
        # A_k = P_k (P^-_k)^-1 (= I - K H) and K R K^T = P_k - A_k P_k
        a = _scaled_solve(pp[k], pf[k]).T
        kr = pf[k] - a @ pf[k]
        amat[k], umat[k] = a, 0.5 * (kr + kr.T)
    pa = {k0: pf[k0]}
    for k in range(k0, hi):
        m = amat[k + 1] @ fs[k]
        pa[k + 1] = m @ pa[k] @ m.T + umat[k + 1]
    tm, nm = {n - 1: eye}, {n - 1: np.zeros((w, w))}
    for k in range(n - 2, lo - 1, -1):
        g, f = gain[k], fs[k]
        tm[k] = eye - g @ f + g @ tm[k + 1] @ amat[k + 1] @ f
        nk = g @ (tm[k + 1] @ umat[k + 1] @ tm[k + 1].T + nm[k + 1]) @ g.T
        nm[k] = 0.5 * (nk + nk.T)
    igf = {k: eye - gain[k] @ fs[k] for k in range(lo, hi)}
    amt = {k: (amat[k + 1] @ fs[k]).T for k in range(lo, hi)}
    return igf, amt, pa, tm, nm


def noise_marginal(chain: mech.Chain, k: int) -> np.ndarray:
    """The error covariance of sample ``k``'s estimate under the measurement
    noise alone (:func:`noise_covariance`; (w, w), with the shot-wide
    unknowns' part)."""
    _, _, pa, tm, nm = _noise_parts(chain, k, k)
    out = tm[k] @ pa[k] @ tm[k].T + nm[k]
    r = chain.lowrank()
    if r is not None:
        out = out + r[k] @ r[k].T
    return 0.5 * (out + out.T)


def noise_covariance(chain: mech.Chain, lo: int, hi: int, u: np.ndarray) -> np.ndarray:
    """The joint covariance of the errors of the speeds ``u_k . v_k`` (``k =
    lo .. hi``) that the measurement noise (and the filter's prior) makes,
    where the path itself follows the motion model without process noise.

    The smoother's posterior (:func:`magfilter.mechanics.lag_covariances`) also carries the
    process noise: the white acceleration it needs to follow a deceleration
    of 1e5 m/s^2, and the moment's random walk.  The simulated path has
    neither (it follows the drag law exactly), and the posterior is then
    wider than the errors: the drag-law fit's chi2/dof 0.17-0.22 at 1 %
    noise, the depth's z RMS 0.3-0.8 (benchmarks/results/mechanics.md,
    session 16).  Here each estimate is a linear function of the filter's
    errors: the filter's ``e_k = A_k F e_{k-1} + u_k`` with ``A_k = P_k
    (P^-_k)^-1`` (``= I - K H``) and ``Cov(u_k) = K R K^T = P_k - A_k
    P_k``, whose covariance ``Pa_k`` goes forward from the pass's first
    sample (``Pa_{k0} = P_{k0}``, the prior's error kept); the smoother's
    ``s_k = (I - G_k F) e_k + G_k s_{k+1}`` (no ``w``), so ``s_k = T_k e_k
    + n_k`` with ``T_k = I - G_k F + G_k T_{k+1} A_{k+1} F`` and ``n_k``
    (covariance ``N_k``) independent of every earlier error; then
    ``Cov(s_i, s_j) = (I - G_i F) Pa_i Phi_ji^T T_j^T + G_i Cov(s_{i+1},
    s_j)`` (``Phi_ji`` the filter's error propagation from ``i`` to ``j``)
    and ``Cov(s_j, s_j) = T_j Pa_j T_j^T + N_j``.  Shot-wide unknowns
    (:class:`magfilter.mechanics.Chain`'s low-rank part) keep their posterior covariance.

    The std this gives is honest only where the path follows the motion
    model without process noise (a simulated shot's law); on a real record
    the path's own departures are in the residuals, and what guards the
    law's covariance there is the inflation by the fit's chi2/dof under
    this covariance (:func:`drag_law`), not this covariance.

    Parameters
    ----------
    chain : Chain
        With ``noise`` covering ``lo .. hi`` (:func:`covers`).
    lo, hi : int
        The first and last sample (``hi`` included).
    u : (hi - lo + 1, 3) array
        The unit directions the speeds are taken along.

    Returns
    -------
    (m, m) array
    """
    igf, amt, pa, tm, nm = _noise_parts(chain, lo, hi)
    gain = chain.noise[2]
    m = hi - lo + 1
    out = np.empty((m, m))
    ue = np.zeros((m, gain.shape[-1]))
    ue[:, mech.VEL] = u
    for jj in range(m):
        j = lo + jj
        col = (tm[j] @ pa[j] @ tm[j].T + nm[j]) @ ue[jj]
        out[jj, jj] = ue[jj] @ col
        phi = tm[j].T @ ue[jj]
        for ii in range(jj - 1, -1, -1):
            i = lo + ii
            phi = amt[i] @ phi
            col = igf[i] @ (pa[i] @ phi) + gain[i] @ col
            out[ii, jj] = out[jj, ii] = ue[ii] @ col
    r = chain.lowrank()
    if r is not None:
        ru = np.einsum("ic,icr->ir", u, r[lo:hi + 1, mech.VEL, :])
        out = out + ru @ ru.T
    return out


def noise_sandwich(chain: mech.Chain, idx: np.ndarray, u: np.ndarray, t: np.ndarray, s: np.ndarray, cov: np.ndarray,
                   t0: float, theta: np.ndarray, cov_theta: np.ndarray) -> tuple[np.ndarray, float] | str:
    """The fit's parameter covariance under the measurement noise alone.

    The law is fitted with the smoother's posterior ``C`` of the speeds as
    weights (:func:`magfilter.mechanics.gls_fit`); their errors' covariance ``C_n`` is the
    measurement noise's (:func:`noise_covariance`), so the estimate's
    covariance is the sandwich ``M J^T C^-1 C_n C^-1 J M`` with ``M =
    (J^T C^-1 J)^-1`` (``cov_theta``) and ``J`` the law's speeds' Jacobian
    at ``theta``.  Also the fit's residual chi-square under ``C_n`` (which
    :func:`drag_law` inflates by where it exceeds the degrees of freedom:
    errors the noise alone does not explain, e.g. the smoother's lag
    behind the deceleration).

    Returns
    -------
    (cov_theta, chi2) or, where ``C_n`` is not positive definite, a string
    saying so (the caller keeps the posterior's covariance).
    """
    from scipy.linalg import cho_factor, cho_solve

    cn = noise_covariance(chain, int(idx[0]), int(idx[-1]), u)
    sc = np.sqrt(np.abs(np.diag(cov)))
    scn = np.sqrt(np.abs(np.diag(cn)))
    if not (np.all(np.isfinite(cn)) and np.all(scn > 0)):
        return "the measurement noise's covariance has non-finite or non-positive variances"
    try:
        fn = cho_factor(cn / np.outer(scn, scn), lower=True)
    except np.linalg.LinAlgError:
        return "the measurement noise's covariance of the speeds is not positive definite"
    fc = cho_factor(cov / np.outer(sc, sc), lower=True)
    mag = np.maximum(np.abs(theta), [1.0, 1e3, 1e-2])
    jac = np.empty((t.size, 3))
    for i in range(3):
        e = np.zeros(3)
        e[i] = 1e-6 * mag[i]
        jac[:, i] = (mech.poncelet_speed(t, t0, *(theta + e)) - mech.poncelet_speed(t, t0, *(theta - e))) / (2 * e[i])
    cj = cho_solve(fc, jac / sc[:, None]) / sc[:, None]          # C^-1 J
    bread = cj.T @ cn @ cj
    out = cov_theta @ bread @ cov_theta
    res = (s - mech.poncelet_speed(t, t0, *theta)) / scn
    return 0.5 * (out + out.T), float(res @ cho_solve(fn, res))


def drag_law(chain: mech.Chain, acc: np.ndarray, valid: np.ndarray, entry_x: float, exit_x: float,
             physical: bool = True) -> tuple[dict, mech.LawFacts] | None:
    """:func:`magfilter.mechanics.drag_law` with the parameter covariance
    under the measurement noise alone (:func:`noise_sandwich`, inflated by
    the fit's chi2/dof under it where above one) where :func:`covers` holds
    for the fitted samples; ``law_covariance`` says which covariance the
    stds are, ``chi2_dof_noise`` the fit's chi2/dof under ``C_n`` (NaN where
    not formed).  The law itself (c0, c2, speeds, depth) is the library's."""
    calls: list = []
    fit = mech.gls_fit

    def watched(t, s, cov, t0, theta0, **kw):
        got = fit(t, s, cov, t0, theta0, **kw)
        calls.append((t, s, cov, t0, got))
        return got

    mech.gls_fit = watched
    try:
        got = _LIBRARY["drag_law"](chain, acc, valid, entry_x, exit_x, physical)
    finally:
        mech.gls_fit = fit
    if got is None:
        return None
    out, facts = got
    out.update(chi2_dof_noise=np.nan, law_covariance="the smoother's posterior")
    # (a bounded fit, "ok (with c0, c2 >= 0: ...)": the last call, the bounded one's)
    if not out["fit_status"].startswith("ok") or not calls:
        return out, facts
    t, s, cov, t0, (theta, cth, _) = calls[-1]
    idx = np.searchsorted(chain.time, t)
    if not (covers(chain, int(idx[0]), int(idx[-1])) and np.array_equal(chain.time[idx], t)):
        return out, facts
    v = chain.x[idx, mech.VEL]
    u = v / np.linalg.norm(v, axis=1)[:, None]
    got = noise_sandwich(chain, idx, u, t, s, cov, t0, theta, cth)
    if isinstance(got, str):
        out["law_covariance"] += f" ({got})"
        return out, facts
    cth, chi2_noise = got
    dof = max(idx.size - 3, 1)
    cth = cth * max(1.0, chi2_noise / dof)
    sd = np.sqrt(np.maximum(np.diag(cth), 0.0))
    out.update(c0_std=float(sd[1]), c2_std=float(sd[2]), c0_c2_corr=float(cth[1, 2] / max(sd[1] * sd[2], 1e-300)),
               entry_speed_std=float(sd[0]), chi2_dof_noise=float(chi2_noise / dof),
               law_covariance="the measurement noise's (sandwich)")
    if out["stopped_inside"]:
        # at the reported law (a bounded fit's parameter at its bound written as 0)
        out["penetration_depth_std"] = mech.penetration_depth(
            np.array([out["entry_speed"], out["c0"], out["c2"]]), cth)[1]
    return out, facts


def attach(track: Track, shot: Shot, chain: mech.Chain, acc: tuple[np.ndarray, np.ndarray] | None = None,
           note: str | None = None) -> Track:
    """:func:`magfilter.mechanics.attach` (whose drag law is then
    :func:`drag_law`, once installed) with the track depth's std the
    measurement noise's error of the held position (:func:`noise_marginal`)
    where :func:`covers` holds for the last valid sample;
    ``track_depth_covariance`` says which."""
    before = track.mechanics
    tr = _LIBRARY["attach"](track, shot, chain, acc, note)
    m = tr.mechanics
    if m is None or m is before:
        return tr
    m["track_depth_covariance"] = "the smoother's posterior"
    valid = tr.valid
    last = int(np.flatnonzero(valid)[-1]) if valid.any() else -1
    if np.isfinite(m["track_depth"]) and last >= 0 and covers(chain, last, last):
        m["track_depth_std"] = float(np.sqrt(max(noise_marginal(chain, last)[0, 0], 0.0)))
        m["track_depth_covariance"] = "the measurement noise's"
    return tr


def install() -> None:
    """Take the measurement noise's covariances in every drag law and track
    depth from here on (:func:`drag_law`, :func:`attach`; the chains from
    :func:`rts_chain` and :func:`with_tail`)."""
    mech.drag_law, mech.attach, mech.rts_chain, mech.with_tail = drag_law, attach, rts_chain, with_tail


def uninstall() -> None:
    """Put the library's :func:`magfilter.mechanics.drag_law`, ``attach``,
    ``rts_chain`` and ``with_tail`` back."""
    for name, fn in _LIBRARY.items():
        setattr(mech, name, fn)
