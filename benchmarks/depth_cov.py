"""The drag law's depth interval against its parts' (issue 14, session 18).

For each shot (a scenario that stops inside the target, a layout, a noise
level, a seed) the rts track's law fit is captured where
:func:`magfilter.mechanics.drag_law` makes it: the fitted samples' times and
speeds, their joint covariance, the fit's ``theta = (v_e, c0, c2)`` and its
3x3 covariance, the true speeds at those samples and the scenario's true
law.  ``report`` compares, over the shots, the empirical covariance of
``theta``'s errors with the mean reported one, the depth's std by the delta
method and by Monte Carlo through the depth, the gradient against its
analytic form, the speeds' errors in the directions the fit uses, the
chain's position at the fitted run's ends, the track's x and vx z RMS by
speed, and the track's own depth (:func:`magfilter.mechanics.track_depth`).
``CONFIG.json``: an inline configuration override of rts (default none).

Usage::

    python benchmarks/depth_cov.py run SCENARIO LAYOUT NOISE FIRST-LAST OUT.npz [CONFIG.json]
    python benchmarks/depth_cov.py report OUT.npz [...]
"""

from __future__ import annotations

import json
import sys
import time
import warnings

import numpy as np

from magfilter import mechanics
from magfilter.estimators import run_method
from magfilter.layouts import load_layout
from magfilter.scenario import load_scenario, simulate

SPEED_BINS = (1e-9, 0.05, 0.2, 0.4, 0.6, 0.8)
"""Edges of the true speed's fraction of the entry speed for the track's
z RMS inside the target (below the first: at rest)."""


def true_depth(th: np.ndarray) -> float:
    """The law's depth, ``ln(1 + c2 v^2 / c0) / (2 c2)``."""
    v, a, b = th
    return float(np.log1p(b * v * v / a) / (2 * b))


def depth_grad(th: np.ndarray) -> np.ndarray:
    """Analytic gradient of :func:`true_depth` in ``(v, c0, c2)``."""
    v, a, b = th
    r = b * v * v / a
    return np.array([v / (a * (1 + r)), -r / (2 * a * b * (1 + r)), -np.log1p(r) / (2 * b * b) + v * v / (2 * a * b * (1 + r))])


def one(sc, layout: str, noise: float, seed: int, cfg: dict | None = None) -> dict:
    """One shot: the captured fit (``t, s, cov, theta, cov_theta, chi2``), the
    true speeds at the samples, the reported mechanics and the track's depth."""
    shot = simulate(sc, load_layout(layout), noise=noise, seed=seed)
    cap: dict = {}
    fit = mechanics.gls_fit

    def spy(t, s, cov, t0, theta0, nonneg=False):
        out = fit(t, s, cov, t0, theta0, nonneg=nonneg)
        cap.update(t=np.array(t), s=np.array(s), cov=np.array(cov), t0=float(t0), theta=out[0], cov_theta=out[1],
                   chi2=out[2])
        return out

    lagc = mechanics.lag_covariances

    def spy_lag(chain, max_lag, sl=mechanics.VEL):
        # the fitted run's covariance without the shot-wide unknowns' part
        # (the conditional chain alone), projected on the speeds as drag_law does
        out = lagc(chain, max_lag, sl)
        if max_lag != chain.time.size - 1:
            return out
        bare = mechanics.Chain(chain.time, chain.x, chain.conditional(), chain.gain, chain.ok)
        cv = lagc(bare, max_lag, sl)
        u = chain.x[:, sl] / np.linalg.norm(chain.x[:, sl], axis=1)[:, None]
        m = chain.time.size
        cov = np.empty((m, m))
        for lag in range(m):
            c = np.einsum("ic,icd,id->i", u[: m - lag], cv[lag, : m - lag], u[lag:])
            cov[np.arange(m - lag), np.arange(lag, m)] = c
            cov[np.arange(lag, m), np.arange(m - lag)] = c
        cap["cov_conditional"] = cov
        # the first and last fitted samples' position and velocity: their
        # estimates, marginals and cross-covariance (the chain's)
        cap["ends_x"] = chain.x[[0, -1], :6]
        cap["ends_p"] = chain.p[[0, -1], :6, :6]
        cap["ends_cross"] = lagc(chain, max_lag, slice(0, 6))[max_lag, 0]
        return out

    mechanics.gls_fit = spy
    mechanics.lag_covariances = spy_lag
    t_start = time.perf_counter()
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            tr = run_method(shot, "rts", cfg or None, progress=False)
    finally:
        mechanics.gls_fit = fit
        mechanics.lag_covariances = lagc
    k = np.searchsorted(shot.time, cap["t"])
    assert np.allclose(shot.time[k], cap["t"])
    m = tr.mechanics
    # the track's x and vx errors and variances inside the target, by the
    # true speed's fraction of the entry speed (SPEED_BINS; the last bin: at rest)
    sp = np.linalg.norm(shot.truth[:, 3:6], axis=1) / np.linalg.norm(sc.velocity)
    inside = (shot.truth[:, 0] > sc.entry_x) & tr.valid
    b = np.digitize(sp, SPEED_BINS)
    var = np.stack([tr.covariance[:, 0, 0], tr.covariance[:, 3, 3]], axis=1)
    e2 = (tr.state[:, [0, 3]] - shot.truth[:, [0, 3]]) ** 2
    bins = np.array([[e2[inside & (b == i)].sum(axis=0).tolist() + var[inside & (b == i)].sum(axis=0).tolist()
                      + (e2 / var)[inside & (b == i)].sum(axis=0).tolist() + [float(np.sum(inside & (b == i)))]]
                     for i in range(len(SPEED_BINS) + 1)])[:, 0]
    return dict(cap, bins=bins, seed=seed, seconds=time.perf_counter() - t_start,
                s_true=np.linalg.norm(shot.truth[k, 3:6], axis=1), ends_true=shot.truth[k[[0, -1]], :6],
                truth=np.array([np.linalg.norm(sc.velocity), sc.c0, sc.drag]),
                rest_x=float(shot.truth[-1, 0] - sc.entry_x),
                reported=np.array([m[q] for q in ("entry_speed", "c0", "c2", "penetration_depth",
                                                   "penetration_depth_std", "track_depth", "track_depth_std",
                                                   "chi2_dof")]))


def save(rows: list[dict], out: str) -> None:
    """Rows as one npz: per-shot arrays of unequal length as object arrays."""
    keys = rows[0].keys()
    np.savez(out, **{q: np.array([r[q] for r in rows], dtype=object) for q in keys})


def load(files: list[str]) -> list[dict]:
    """The rows of one or more npz files."""
    rows = []
    for f in files:
        z = np.load(f, allow_pickle=True)
        n = len(z["seed"])
        rows += [{q: np.asarray(z[q][i], float) for q in z.files} for i in range(n)]
    return rows


def report(rows: list[dict], rng: np.random.Generator) -> str:
    """Plain-text diagnosis over the shots (the module docstring's list)."""
    n = len(rows)
    err = np.array([r["theta"] - r["truth"] for r in rows])
    covs = np.array([r["cov_theta"] for r in rows])
    mean_cov = covs.mean(axis=0)
    emp = err.T @ err / n
    sd_m, sd_e = np.sqrt(np.diag(mean_cov)), np.sqrt(np.diag(emp))
    lines = [f"shots {n} (seeds {min(r['seed'] for r in rows)}-{max(r['seed'] for r in rows)}), "
             f"samples fitted {int(np.median([len(r['t']) for r in rows]))} (median), "
             f"chi2/dof {np.median([r['chi2'] / max(len(r['t']) - 3, 1) for r in rows]):.3f} (median)",
             "theta = (v_e, c0, c2): RMS error " + " ".join(f"{v:.4g}" for v in sd_e)
             + " | mean reported std " + " ".join(f"{v:.4g}" for v in sd_m),
             "correlation, empirical (about the truth): "
             + " ".join(f"{emp[i, j] / (sd_e[i] * sd_e[j]):+.4f}" for i, j in ((0, 1), (0, 2), (1, 2)))
             + " | mean reported: " + " ".join(f"{mean_cov[i, j] / (sd_m[i] * sd_m[j]):+.4f}"
                                              for i, j in ((0, 1), (0, 2), (1, 2))) + "  (v-c0, v-c2, c0-c2)"]
    # z of theta in the reported covariance's eigen-directions
    w, vec = np.linalg.eigh(mean_cov / np.outer(sd_m, sd_m))
    zz = np.array([[(vec[:, i] @ (e / sd_m)) / np.sqrt(vec[:, i] @ (c / np.outer(sd_m, sd_m)) @ vec[:, i])
                    for i in range(3)] for e, c in zip(err, covs)])
    lines.append("reported correlation's eigen-directions (scaled): eigenvalues " + " ".join(f"{v:.3g}" for v in w)
                 + " | z RMS along each " + " ".join(f"{v:.2f}" for v in np.sqrt(np.mean(zz ** 2, axis=0))))
    # as reported: the covariance inflated by max(1, chi2/dof) (drag_law), the depth's std drag_law's
    infl = np.array([max(1.0, r["chi2"] / max(len(r["t"]) - 3, 1)) for r in rows])
    zp = err / np.sqrt(np.diagonal(covs, axis1=1, axis2=2) * infl[:, None])
    zdep = np.array([(r["reported"][3] - true_depth(r["truth"])) / r["reported"][4] for r in rows])
    lines.append("as reported, 95 % covered / z RMS: " + ", ".join(
        f"{nm} {int(np.sum(np.abs(v) <= 1.96))}/{n} {np.sqrt(np.mean(v ** 2)):.2f}"
        for nm, v in zip(("v_e", "c0", "c2", "depth"), list(zp.T) + [zdep])))
    z3 = [e @ np.linalg.solve(c, e) for e, c in zip(err, covs)]
    lines.append(f"theta's NEES (3 dof) mean {np.mean(z3):.2f}")
    # the depth
    d_true = np.array([true_depth(r["truth"]) for r in rows])
    d_hat = np.array([true_depth(r["theta"]) for r in rows])
    lib = [mechanics.penetration_depth(r["theta"], r["cov_theta"]) for r in rows]
    d_lib, s_lib = np.array([q[0] for q in lib]), np.array([q[1] for q in lib])
    s_an = np.array([np.sqrt(depth_grad(r["theta"]) @ r["cov_theta"] @ depth_grad(r["theta"])) for r in rows])
    s_mc = []
    for r in rows:
        draw = rng.multivariate_normal(r["theta"], r["cov_theta"], 20000)
        dd = np.log1p(draw[:, 2] * draw[:, 0] ** 2 / draw[:, 1]) / (2 * draw[:, 2])
        s_mc.append(np.std(dd[np.isfinite(dd)]))
    s_mc = np.array(s_mc)
    g_emp = np.array([depth_grad(r["truth"]) for r in rows])
    lines += [f"true depth {d_true[0] * 1e3:.3f} mm (truth's rest x from entry {np.mean([r['rest_x'] for r in rows]) * 1e3:.3f})",
              f"law's depth: error RMS {1e3 * np.sqrt(np.mean((d_hat - d_true) ** 2)):.3f} mm (mean {1e3 * np.mean(d_hat - d_true):+.3f}); "
              f"std median: library {1e3 * np.median(s_lib):.3f}, analytic gradient {1e3 * np.median(s_an):.3f}, "
              f"Monte Carlo {1e3 * np.median(s_mc):.3f} mm; z RMS {np.sqrt(np.mean(((d_lib - d_true) / s_lib) ** 2)):.2f}",
              f"  the empirical theta covariance through the gradient: {1e3 * np.sqrt(np.mean([g @ emp @ g for g in g_emp])):.3f} mm; "
              f"mean reported through it {1e3 * np.sqrt(np.mean([g @ mean_cov @ g for g in g_emp])):.3f} mm",
              "  gradient (analytic at truth) " + " ".join(f"{v:.4g}" for v in g_emp[0])
              + "; its terms' stds (reported) " + " ".join(f"{1e3 * abs(g) * s:.2f}" for g, s in zip(g_emp[0], sd_m))
              + " mm"]
    td, ts = np.array([r["reported"][5] for r in rows]), np.array([r["reported"][6] for r in rows])
    rest = np.array([r["rest_x"] for r in rows])
    ok = np.isfinite(td)
    if ok.any():
        lines.append(f"track's depth ({ok.sum()} shots): error RMS (to the truth's rest x) "
                     f"{1e3 * np.sqrt(np.mean((td[ok] - rest[ok]) ** 2)):.3f} mm, std median {1e3 * np.median(ts[ok]):.3f}, "
                     f"z RMS {np.sqrt(np.mean(((td[ok] - rest[ok]) / ts[ok]) ** 2)):.2f}; "
                     f"law - track RMS {1e3 * np.sqrt(np.mean((d_lib[ok] - td[ok]) ** 2)):.3f} mm")
    # the speeds' errors in the depth's direction: depth error = w^T e with w = C^-1 J M g
    zs, zall, zd = [], [], []
    for r in rows:
        e = r["s"] - r["s_true"]
        c = r["cov"]
        lo = np.linalg.cholesky(c)
        we = np.linalg.solve(lo, e)
        zall.append(we @ we / len(e))
        zs.append(np.mean(e ** 2 / np.diag(c)))
        jj = np.empty((len(e), 3))
        for i in range(3):
            h = np.zeros(3)
            h[i] = 1e-6 * max(abs(r["theta"][i]), 1e-3)
            jj[:, i] = (mechanics.poncelet_speed(r["t"], r["t0"], *(r["theta"] + h))
                        - mechanics.poncelet_speed(r["t"], r["t0"], *(r["theta"] - h))) / (2 * h[i])
        ci_j = np.linalg.solve(c, jj)
        mm = np.linalg.inv(jj.T @ ci_j)
        wv = ci_j @ mm @ depth_grad(r["theta"])
        zd.append((wv @ e) / np.sqrt(wv @ c @ wv))
    lines.append(f"speeds' errors at the samples: z RMS per sample {np.sqrt(np.mean(zs)):.2f}, whitened by the joint "
                 f"covariance {np.sqrt(np.mean(zall)):.2f}; linear depth functional w^T e: z RMS {np.sqrt(np.mean(np.square(zd))):.2f}")
    lines.append("theta's mean error " + " ".join(f"{v:+.4g}" for v in err.mean(axis=0))
                 + f" (its standard error {' '.join(f'{v:.3g}' for v in err.std(axis=0) / np.sqrt(n))})")
    # the speeds' errors in the joint covariance's eigen-directions (by rank, largest first)
    ranks = (0, 1, 2, 3, 5, 10, 20, 50)
    zr = []
    for r in rows:
        e = r["s"] - r["s_true"]
        w_, v_ = np.linalg.eigh(r["cov"])
        w_, v_ = w_[::-1], v_[:, ::-1]
        zr.append([(v_[:, k] @ e) ** 2 / w_[k] for k in ranks])
    lines.append("speeds' errors along the joint covariance's eigenvectors (rank " + ", ".join(map(str, ranks))
                 + "): z RMS " + " ".join(f"{v:.2f}" for v in np.sqrt(np.mean(zr, axis=0))))
    if "cov_conditional" in rows[0]:
        part, zc = [], []
        for r in rows:
            e = r["s"] - r["s_true"]
            c, cc = r["cov"], r["cov_conditional"]
            jj = _jac(r)
            ci_j = np.linalg.solve(c, jj)
            mm = np.linalg.inv(jj.T @ ci_j)
            wv = ci_j @ mm @ depth_grad(r["theta"])
            part.append((wv @ cc @ wv) / (wv @ c @ wv))
            zc.append((wv @ e) / np.sqrt(wv @ cc @ wv))
        lines.append(f"depth functional's variance: conditional chain's share {np.median(part):.3f} (median), "
                     f"z RMS under it alone {np.sqrt(np.mean(np.square(zc))):.2f}")
    if "ends_x" in rows[0]:
        ee = np.array([r["ends_x"] - r["ends_true"] for r in rows])     # (n, 2, 6)
        dx = ee[:, 1, 0] - ee[:, 0, 0]
        vd = np.array([r["ends_p"][0][0, 0] + r["ends_p"][1][0, 0] - 2 * r["ends_cross"][0, 0] for r in rows])
        rho = np.array([r["ends_cross"][0, 0] / np.sqrt(r["ends_p"][0][0, 0] * r["ends_p"][1][0, 0]) for r in rows])
        ex0, ex1 = ee[:, 0, 0], ee[:, 1, 0]
        lines.append(f"x at the first / last fitted sample: error RMS {1e3 * np.sqrt(np.mean(ex0 ** 2)):.3f} / "
                     f"{1e3 * np.sqrt(np.mean(ex1 ** 2)):.3f} mm, std median "
                     f"{1e3 * np.median([np.sqrt(r['ends_p'][0][0, 0]) for r in rows]):.3f} / "
                     f"{1e3 * np.median([np.sqrt(r['ends_p'][1][0, 0]) for r in rows]):.3f}; their correlation: "
                     f"empirical {np.mean(ex0 * ex1) / np.sqrt(np.mean(ex0 ** 2) * np.mean(ex1 ** 2)):+.3f}, "
                     f"the chain's {np.median(rho):+.3f} (median); the difference: error RMS "
                     f"{1e3 * np.sqrt(np.mean(dx ** 2)):.3f} mm, std median {1e3 * np.median(np.sqrt(vd)):.3f}, "
                     f"z RMS {np.sqrt(np.mean(dx ** 2 / vd)):.2f}")
    if "bins" in rows[0]:
        bb = np.sum([r["bins"] for r in rows], axis=0)       # (bins, 7): e2 x, vx; var x, vx; z2 x, vx; count
        names = ["rest"] + [f"{lo:g}-{hi:g}" for lo, hi in zip((0,) + SPEED_BINS[1:], SPEED_BINS[1:] + (1,))]
        lines.append("track inside the target by true speed / entry speed: " + "; ".join(
            f"{nm} ({int(q[6])}): x err {1e3 * np.sqrt(q[0] / q[6]):.2f} std {1e3 * np.sqrt(q[2] / q[6]):.2f} mm z {np.sqrt(q[4] / q[6]):.2f}, "
            f"vx err {np.sqrt(q[1] / q[6]):.2f} std {np.sqrt(q[3] / q[6]):.2f} m/s z {np.sqrt(q[5] / q[6]):.2f}"
            for nm, q in zip(names, bb) if q[6] > 0))
    return "\n".join(lines)


def _jac(r: dict) -> np.ndarray:
    """The law's speeds' Jacobian in theta at the fit (central differences)."""
    jj = np.empty((len(r["t"]), 3))
    for i in range(3):
        h = np.zeros(3)
        h[i] = 1e-6 * max(abs(r["theta"][i]), 1e-3)
        jj[:, i] = (mechanics.poncelet_speed(r["t"], r["t0"], *(r["theta"] + h))
                    - mechanics.poncelet_speed(r["t"], r["t0"], *(r["theta"] - h))) / (2 * h[i])
    return jj


def main(argv: list[str]) -> int:
    if argv[:1] == ["report"]:
        print(report(load(argv[1:]), np.random.default_rng(0)))
        return 0
    scen, layout, noise, seeds, out = argv[1:6]
    cfg = json.loads(argv[6]) if len(argv) > 6 else None
    a, b = map(int, seeds.split("-"))
    sc = load_scenario(scen)
    rows = []
    for seed in range(a, b + 1):
        rows.append(one(sc, layout, float(noise), seed, cfg))
        save(rows, out)
        print(seed, round(rows[-1]["seconds"]), rows[-1]["theta"], flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
