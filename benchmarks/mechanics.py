"""Monte Carlo check of the penetration mechanics (issue 14).

Shots of the scenarios with known drag laws (``sand_poncelet``: c0 = 3e4 m/s^2,
c2 = 0.47 1/m through a 0.9 m bed; ``sand_stop``: stops inside a 1.4 m bed)
on the eight and ten sensor layouts at 0.1 % and 1 % noise, over noise
seeds, tracked by ``rts`` and ``graph``.  For each: the error of c0 and c2,
of the entry and exit speed and of the penetration depth, whether the 95 %
intervals cover the truth, and the acceleration's RMSE inside the target
against the mean deceleration, with the coverage of its 95 % bands.  A
second table compares ways of differentiating the RTS track (fixed windows
against the per-sample ICI rule the tracks use).

Usage::

    python benchmarks/mechanics.py [--seeds 20] [--stop-seeds 10] [--stop-layouts ten,eight]
        [--stop-noise 0.001,0.01] [--methods rts,graph] [--out benchmarks/results/mechanics.md]

Prints markdown; the per-shot rows go beside the table as JSON.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import warnings
from pathlib import Path

import law_noise
import numpy as np

from magfilter import mechanics as mech
from magfilter.config import load_config
from magfilter.estimators import run_method, smoothing, trajectory
from magfilter.estimators.offsets import shot_channels
from magfilter.layouts import load_layout
from magfilter.scenario import load_scenario, simulate

VARIANTS = {"graph-poncelet": ("graph", {"graph": {"drag_model": "poncelet", "drag_q_accel": 1e4}}),
            **{f"graph-poncelet-q1e{e}": ("graph", {"graph": {"drag_model": "poncelet", "drag_q_accel": 10.0 ** e}})
               for e in range(1, 6)},
            "graph-no-drag": ("graph", {"graph": {"drag_model": "none"}}),
            "graph-fixed-q": ("graph", {"graph": {"drag_q_accel": 1e4, "drag_q_select": "fixed", "q_dipole_select": "fixed"}}),
            "graph-fixed-offsets": ("graph", {"graph": {"pretrigger_offsets": "fixed"}}),
            "graph-qdipole-likelihood": ("graph", {"graph": {"q_dipole_select": "likelihood"}}),
            "graph-qdipole-fixed": ("graph", {"graph": {"q_dipole_select": "fixed"}}),
            "rts-qdipole-auto": ("rts", {"ukf": {"q_dipole_select": "auto"}}),
            "rts-qdipole-fixed": ("rts", {"ukf": {"q_dipole_select": "fixed"}}),
            "rts-dipole": ("rts", {"model": {"source": "dipole"}}),
            "rts-rest-keep": ("rts", {"ukf": {"smoother_rest": "keep"}}),
            "rts-stop-rise": ("rts", {"ukf": {"stop_walk": "rise"}}),
            "rts-stop-plateau": ("rts", {"ukf": {"stop_walk": "plateau"}}),
            **{f"{m}-rest-{r}": (m, {"ukf": {"smoother_rest": r}}) for m in ("rts", "graph") for r in ("cut", "hold")},
            **{f"graph-jerk-1e{e}": ("graph", {"graph": {"motion": "white_jerk", "q_jerk": 10.0 ** e}})
               for e in range(9, 15)}}
"""Method names beside the estimators': a method and its configuration
(``graph-poncelet``: the drag law as the graph's motion model inside the
target, white acceleration 1e4 m^2/s^3; ``graph-jerk-Q``: the white-jerk model, acceleration
variables with white jerk of density Q m^2/s^5; ``graph-no-drag``: the constant-velocity
prior everywhere (the graph's default before drag_model = "auto"); ``graph-fixed-offsets``: the pre-trigger offsets taken as exact, as
before they became variables; ``graph-fixed-q``: drag_q_accel and q_dipole as configured, 1e4 and 1e10,
not chosen by the likelihood, the default before session 6; ``graph-qdipole-likelihood``: q_dipole chosen by the
likelihood on a point dipole too, the default of session 6's runs; ``graph-qdipole-fixed``: q_dipole as
configured, 1e10, the default on a point dipole before session 8; ``rts-qdipole-auto``: rts with
[ukf] q_dipole_select = "auto", q_dipole by the filter's likelihood where its track stops inside (the
default since session 10); ``rts-qdipole-fixed``: q_dipole as configured, the default before; ``rts-dipole``:
rts with [model] source = "dipole", no source test; ``rts-rest-keep``: rts with [ukf] smoother_rest = "keep",
the samples after the track comes to rest kept in the smoother's passes, the default before session 12;
``rts-rest-cut`` / ``rts-rest-hold`` (and the graph's): [ukf] smoother_rest = "cut" (those samples left out) or
"hold" (the rest model: the state held at rest from there, the samples' voltages measuring the offsets))."""

EDGE = 10
"""Samples next to the planes left out of the 'interior' acceleration RMSE."""


def truth_mechanics(sc, shot) -> dict:
    """The law's truth: acceleration (N, 3), inside mask, entry/exit speed, depth."""
    x = shot.truth
    s = np.linalg.norm(x[:, 3:6], axis=1)
    e = x[:, 3:6] / np.maximum(s, 1e-300)[:, None]
    inside = (x[:, 0] > sc.entry_x) & (x[:, 0] < sc.exit_x) & (s > 0)
    acc = np.where(inside[:, None], -(sc.c0 + sc.drag * s[:, None] ** 2) * e, 0.0)
    after = np.flatnonzero(x[:, 0] > sc.exit_x)
    exit_speed = float(s[after[0]]) if after.size else np.nan
    v0 = float(np.linalg.norm(sc.velocity))
    depth = mech.penetration_depth(np.array([v0, sc.c0, sc.drag]), np.zeros((3, 3)))[0] if np.isnan(exit_speed) \
        else np.nan
    return {"acc": acc, "inside": inside, "entry_speed": v0, "exit_speed": exit_speed, "c0": sc.c0,
            "c2": sc.drag, "penetration_depth": depth}


def accel_metrics(a: np.ndarray, sd: np.ndarray, truth: dict, valid: np.ndarray) -> dict:
    """RMSE of a_x inside the target over the mean deceleration (all samples
    inside, and the interior EDGE samples away from the planes), and the
    coverage of the 95 % bands."""
    k = np.flatnonzero(truth["inside"] & valid & np.isfinite(a[:, 0]))
    if k.size == 0:
        return {}
    ref = truth["acc"][k, 0]
    err = a[k, 0] - ref
    mean_decel = float(np.mean(-ref))
    inner = (k >= k[0] + EDGE) & (k <= k[-1] - EDGE)
    return {"acc_rmse_rel": float(np.sqrt(np.mean(err ** 2)) / mean_decel),
            "acc_rmse_rel_inner": float(np.sqrt(np.mean(err[inner] ** 2)) / mean_decel) if inner.any() else np.nan,
            "acc_cover": float(np.mean(np.abs(err) <= 1.96 * sd[k, 0])),
            "acc_cover_inner": float(np.mean(np.abs(err[inner]) <= 1.96 * sd[k[inner], 0])) if inner.any() else np.nan,
            "acc_std_rel": float(np.median(sd[k, 0]) / mean_decel)}


def _watch_gls() -> list:
    """Record, for every call of ``mechanics.gls_fit`` from here on, the
    smallest and largest eigenvalue of the speeds' correlation matrix it is
    handed (the drag law's weights: a joint covariance is positive definite)."""
    seen: list = []
    fit = mech.gls_fit

    def watched(t, s, cov, t0, theta0, **kw):
        sd = np.sqrt(np.diag(cov))
        w = np.linalg.eigvalsh(0.5 * (cov + cov.T) / np.outer(sd, sd))
        seen.append((float(w[0]), float(w[-1])))
        return fit(t, s, cov, t0, theta0, **kw)

    mech.gls_fit = watched
    return seen


def _watch_free_law() -> tuple[list, object]:
    """Record, for every call of ``mechanics.drag_law`` from here on, the law
    without the physical-law rule too (``physical=False``: the free fit, the
    library's law before session 18), computed before the law itself, so
    that the other watchers' last call stays the law's own.  Returns the
    list and the unwatched ``drag_law``."""
    seen: list = []
    law = mech.drag_law

    def watched(*a, **k):
        free = law(*a, **dict(k, physical=False))
        seen.append(None if free is None else free[0])
        return law(*a, **k)

    mech.drag_law = watched
    return seen, law


LAW_KEYS = ("c0", "c2", "entry_speed", "exit_speed", "penetration_depth")
"""The law's values a row carries (each with ``_std`` and ``_truth``)."""


def _watch_sandwich() -> list:
    """Record, for every call of ``law_noise.noise_sandwich`` from here on,
    the posterior's stds it replaces (c0, c2, entry speed, the law's depth;
    inflated by the posterior fit's chi2/dof where above one, as
    :func:`magfilter.mechanics.drag_law` did before session 17)."""
    seen: list = []
    fn = law_noise.noise_sandwich

    def watched(chain, idx, u, t, s, cov, t0, theta, cov_theta):
        res = s - mech.poncelet_speed(t, t0, *theta)
        infl = max(1.0, float(res @ np.linalg.solve(cov, res)) / max(t.size - 3, 1))
        cth = cov_theta * infl
        sd = np.sqrt(np.diag(cth))
        seen.append({"c0_std_posterior": sd[1], "c2_std_posterior": sd[2], "entry_speed_std_posterior": sd[0],
                     "penetration_depth_std_posterior": mech.penetration_depth(theta, cth)[1]})
        return fn(chain, idx, u, t, s, cov, t0, theta, cov_theta)

    law_noise.noise_sandwich = watched
    return seen


def one(scenario: str, layout: str, noise: float, seed: int, methods: tuple, variants: bool,
        free_law: list | None = None) -> list[dict]:
    """The rows of one shot; ``free_law``: a list that gets, for each row, the
    same row with the law's free fit (:func:`_watch_free_law`: the law before
    the physical-law rule of session 18, on the same track)."""
    sc = load_scenario(scenario)
    shot = simulate(sc, load_layout(layout), noise=noise, seed=seed)
    truth = truth_mechanics(sc, shot)
    rows = []
    fit = mech.gls_fit
    for method in methods:
        t0 = time.perf_counter()
        seen = _watch_gls()
        plain_sandwich = law_noise.noise_sandwich
        sandwich = _watch_sandwich()
        frees, law = _watch_free_law() if free_law is not None else ([], mech.drag_law)
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                base, cfg = VARIANTS.get(method, (method, None))
                tr = run_method(shot, base, cfg, progress=False)
        finally:
            mech.gls_fit = fit
            law_noise.noise_sandwich = plain_sandwich
            mech.drag_law = law
        row = {"scenario": scenario, "layout": layout, "noise": noise, "seed": seed, "method": method,
               "seconds": time.perf_counter() - t0}
        row["q_dipole"] = float(tr.info.get("q_dipole", np.nan))
        row["smoother_rest"] = str(tr.info.get("auto_smoother_rest", ""))
        row["source_model"] = str(tr.info.get("source_model", ""))
        if seen:
            # the track's own fit is the last call (the graph's drag-law start and rts's stop check come first)
            row["corr_eig_min"], row["corr_eig_max"] = seen[-1]
            row["corr_eig_min_all"] = min(w[0] for w in seen)
        m = tr.mechanics
        for key in LAW_KEYS:
            if m and key in m:
                row[key], row[key + "_std"], row[key + "_truth"] = m[key], m[key + "_std"], truth[key]
        if m:
            row["fit_status"] = str(m.get("fit_status", ""))
        if m:
            row.update({key: m[key] for key in ("chi2_dof_noise", "law_covariance", "track_depth_covariance")
                        if key in m})
            if sandwich and m.get("law_covariance", "").startswith("the measurement noise"):
                row.update(sandwich[-1])        # the track's own fit is the last call
            row.update({"c0_c2_corr": m["c0_c2_corr"], "chi2_dof": m["chi2_dof"], "samples": m["samples"],
                        "entry_speed_track": m["entry_speed_track"], "entry_speed_track_std": m["entry_speed_track_std"],
                        "entry_speed_track_truth": truth["entry_speed"],
                        "deflection": m["deflection"], "deflection_std": m["deflection_std"]})
        row.update(accel_metrics(tr.acceleration, tr.acceleration_std, truth, tr.valid))
        if np.isfinite(truth["penetration_depth"]) and tr.valid.any():
            # the track's own depth as /mechanics carries it (mech.track_depth: NaN where the last
            # valid sample is not at rest), and its last valid sample's x from the entry plane
            # whether at rest or not (the rows' track_depth before session 15's mend)
            last = int(np.flatnonzero(tr.valid)[-1])
            row.update(last_sample_depth=float(tr.state[last, 0] - sc.entry_x),
                       last_sample_depth_std=float(np.sqrt(max(tr.covariance[last, 0, 0], 0.0))),
                       last_sample_depth_truth=truth["penetration_depth"])
            depth, depth_std = mech.track_depth(tr, sc.entry_x)
            row.update(track_depth=depth, track_depth_std=depth_std, track_depth_truth=truth["penetration_depth"])
            if m and np.isfinite(m.get("track_depth_std", np.nan)):
                # /mechanics' std (the measurement noise's where the chain has it), the posterior's apart
                row.update(track_depth_std=m["track_depth_std"], track_depth_std_posterior=depth_std)
        if free_law is not None:
            # the same row with the law's free fit (the track's own law is the last call)
            free = dict(row)
            f = frees[-1] if frees and m else None
            if f is not None and f["fit_status"] != row.get("fit_status"):
                for key in LAW_KEYS:
                    if key in f:
                        free[key], free[key + "_std"] = f[key], f[key + "_std"]
                    free.pop(key + "_std_posterior", None)
                free.update(fit_status=f["fit_status"], c0_c2_corr=f["c0_c2_corr"], chi2_dof=f["chi2_dof"])
            free_law.append(free)
        rows.append(row)
    if variants:
        cfg = load_config()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            run, qa, qd, _ = trajectory.filter_shot(shot, cfg, False, *shot_channels(shot, cfg))
            xs, ps = smoothing.rts_smooth(run, shot.time, qa, qd)
        chain = mech.rts_chain(run, shot.time, xs, ps)
        valid = run.processed
        planes = (sc.entry_x, sc.exit_x)
        seg = mech._segments(valid, chain.x, planes)
        for h in (2, 4, 8, 16, 32):
            a, s = mech.windowed_acceleration(chain, h, valid=valid, seg=seg)
            rows.append({"scenario": scenario, "layout": layout, "noise": noise, "seed": seed,
                         "method": f"rts, fixed h={h}", **accel_metrics(a, s, truth, valid)})
        for gamma in (1.0, 2.0, 3.0):
            a, s, _ = mech.acceleration(chain, valid, planes, gamma=gamma)
            rows.append({"scenario": scenario, "layout": layout, "noise": noise, "seed": seed,
                         "method": f"rts, ICI gamma={gamma:g}", **accel_metrics(a, s, truth, valid)})
    return rows


def _cover(rows: list[dict], key: str) -> str:
    ok = [r for r in rows if key in r and np.isfinite(r.get(key, np.nan)) and np.isfinite(r.get(key + "_truth", np.nan))]
    if not ok:
        return "-"
    hit = [abs(r[key] - r[key + "_truth"]) <= 1.96 * r[key + "_std"] for r in ok]
    return f"{100 * np.mean(hit):.0f} %"


def _zrms(rows: list[dict], key: str) -> str:
    """Root mean square of (estimate - truth) / std: 1 for honest stds."""
    z = [(r[key] - r[key + "_truth"]) / r[key + "_std"] for r in rows
         if key in r and np.isfinite(r.get(key, np.nan)) and np.isfinite(r.get(key + "_truth", np.nan))
         and r.get(key + "_std", 0) > 0]
    return f"{np.sqrt(np.mean(np.square(z))):.2f}" if z else "-"


def _rel(rows: list[dict], key: str) -> tuple[float, float]:
    ok = [r for r in rows if key in r and np.isfinite(r[key])]
    e = np.array([(r[key] - r[key + "_truth"]) / r[key + "_truth"] for r in ok])
    return (float(np.sqrt(np.mean(e ** 2))) if e.size else np.nan,
            float(np.max(np.abs(e))) if e.size else np.nan)


def _median(rows, key):
    v = [r[key] for r in rows if key in r and np.isfinite(r[key])]
    return float(np.median(v)) if v else np.nan


def _mean(rows, key):
    v = [r[key] for r in rows if key in r and np.isfinite(r[key])]
    return float(np.mean(v)) if v else np.nan


def table(rows: list[dict]) -> str:
    groups: dict = {}
    for r in rows:
        groups.setdefault((r["scenario"], r["layout"], r["noise"], r["method"]), []).append(r)
    main = [(k, g) for k, g in groups.items() if "," not in k[3]]
    var = [(k, g) for k, g in groups.items() if "," in k[3]]
    out = ["### Drag law and speeds (95 % interval coverage over seeds)", "",
           "| scenario | layout | noise | method | shots | c2 rel. err RMS / max | c2 within 5 % / 15 % | "
           "c2 rel. std | cover c0 | cover c2 | cover entry (fit / air sample) | cover exit | entry err mean fit / air (m/s) | "
           "depth err RMS (m) | cover depth | chi2/dof median | s/shot |",
           "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for (scn, lay, noise, meth), g in sorted(main):
        rms, mx = _rel(g, "c2")
        e = np.array([abs(r["c2"] - r["c2_truth"]) / r["c2_truth"] for r in g if "c2" in r])
        ent = [r["entry_speed"] - r["entry_speed_truth"] for r in g if "entry_speed" in r]
        air = [r["entry_speed_track"] - r["entry_speed_track_truth"] for r in g if "entry_speed_track" in r]
        dep = [r["penetration_depth"] - r["penetration_depth_truth"] for r in g
               if np.isfinite(r.get("penetration_depth", np.nan)) and np.isfinite(r.get("penetration_depth_truth", np.nan))]
        out.append(f"| {scn} | {lay} | {noise:g} | {meth} | {len(g)} (fit {e.size}) | {100 * rms:.1f} / {100 * mx:.1f} % | "
                   f"{100 * np.mean(e <= 0.05) if e.size else np.nan:.0f} / {100 * np.mean(e <= 0.15) if e.size else np.nan:.0f} % | "
                   f"{100 * _median([dict(x=r['c2_std'] / r['c2_truth']) for r in g if 'c2' in r], 'x'):.1f} % | "
                   f"{_cover(g, 'c0')} | {_cover(g, 'c2')} | {_cover(g, 'entry_speed')} / {_cover(g, 'entry_speed_track')} | "
                   f"{_cover(g, 'exit_speed')} | {np.mean(ent) if ent else np.nan:+.2f} / {np.mean(air) if air else np.nan:+.2f} | "
                   f"{np.sqrt(np.mean(np.square(dep))) if dep else np.nan:.3g} | {_cover(g, 'penetration_depth')} | "
                   f"{_median(g, 'chi2_dof'):.2f} | {_mean(g, 'seconds'):.1f} |")
    out += ["", "### Acceleration inside the target (a_x; RMSE over the mean deceleration)", "",
            "| scenario | layout | noise | method | shots | RMSE all inside | RMSE interior | "
            "95 % band coverage all / interior | median std / mean decel |",
            "|---|---|---|---|---|---|---|---|---|"]
    for (scn, lay, noise, meth), g in sorted(main) + sorted(var):
        out.append(f"| {scn} | {lay} | {noise:g} | {meth} | {len(g)} | {100 * _mean(g, 'acc_rmse_rel'):.1f} % | "
                   f"{100 * _mean(g, 'acc_rmse_rel_inner'):.1f} % | {100 * _mean(g, 'acc_cover'):.0f} / "
                   f"{100 * _mean(g, 'acc_cover_inner'):.0f} % | {100 * _median(g, 'acc_std_rel'):.2f} % |")
    out += ["", f"RMSE is the root of the mean square over every shot's samples inside (the mean of the per-shot "
            f"relative RMSE); 'interior' leaves out {EDGE} samples next to each plane, where the deceleration "
            "jumps from and to zero and a smoothed velocity cannot follow."]
    return "\n".join(out)


def wilson(hit: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson's 95 % interval of a coverage ``hit / n``."""
    if n == 0:
        return np.nan, np.nan
    p = hit / n
    mid, half = (p + z * z / (2 * n)), z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return (mid - half) / (1 + z * z / n), (mid + half) / (1 + z * z / n)


COVER_KEYS = ("c0", "c2", "entry_speed", "exit_speed", "penetration_depth", "track_depth", "last_sample_depth")
"""The coverage table's columns: ``track_depth`` is ``/mechanics``'
(:func:`magfilter.mechanics.track_depth`, at rest only), ``last_sample_depth``
the track's last valid x from the entry plane whether at rest or not."""


def coverage(rows: list[dict], suffix: str = "", keys: tuple = COVER_KEYS) -> str:
    """Per cell and method: the 95 % intervals' coverage of c0, c2, the entry
    and exit speed, the law's depth and the track's depths (:data:`COVER_KEYS`), as hits / shots
    with Wilson's 95 % interval of the coverage, and the z RMS (1 for honest
    stds).  ``suffix``: the stds of key ``KEY + "_std" + suffix`` (``"_posterior"``:
    the smoother's posterior's, where the rows carry the measurement noise's)."""
    groups: dict = {}
    for r in rows:
        if "," not in r["method"]:
            groups.setdefault((r["scenario"], r["layout"], r["noise"], r["method"]), []).append(r)
    out = ["| scenario | layout | noise | method | seeds | " + " | ".join(keys) + " |",
           "|---|---|---|---|---|" + "---|" * len(keys)]
    for (scn, lay, noise, meth), g in sorted(groups.items()):
        seeds = sorted({r["seed"] for r in g})
        cells = []
        for key in keys:
            def std(r: dict) -> float:
                # the suffixed std where the row has it, else the row's own
                return r.get(key + "_std" + suffix, r.get(key + "_std", 0))

            ok = [r for r in g if np.isfinite(r.get(key, np.nan)) and np.isfinite(r.get(key + "_truth", np.nan))
                  and std(r) > 0]
            if not ok:
                cells.append("-")
                continue
            z = np.array([(r[key] - r[key + "_truth"]) / std(r) for r in ok])
            hit = int(np.sum(np.abs(z) <= 1.96))
            lo, hi = wilson(hit, len(ok))
            cells.append(f"{hit}/{len(ok)} ({100 * lo:.0f}-{100 * hi:.0f} %), z RMS {np.sqrt(np.mean(z ** 2)):.2f}")
        out.append(f"| {scn} | {lay} | {noise:g} | {meth} | {seeds[0]}-{seeds[-1]} ({len(seeds)}) | "
                   + " | ".join(cells) + " |")
    return "\n".join(out)


def compare(before: list[dict], after: list[dict]) -> str:
    """Per cell (scenario, layout, noise), each method of ``before`` and of
    ``after`` on one line: c2's error and std, and the calibration (z RMS,
    1 for honest stds) and 95 % coverage of c0, c2, entry and exit speed."""
    cells: dict = {}
    for tag, rows in (("before", before), ("after", after)):
        for r in rows:
            cells.setdefault((r["scenario"], r["layout"], r["noise"]), {}).setdefault((tag, r["method"]), []).append(r)
    keys = ("c0", "c2", "entry_speed", "exit_speed", "penetration_depth")
    out = ["| scenario | layout | noise | run | method | shots | c2 err RMS / max | c2 within 5 / 15 % | c2 rel. std | "
           "z RMS c0 / c2 / entry / exit / depth | cover c0 / c2 / entry / exit / depth | accel RMSE / cover |",
           "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for cell in sorted(cells):
        for (tag, meth), g in sorted(cells[cell].items(), key=lambda kv: (kv[0][0] != "before", kv[0][1])):
            rms, mx = _rel(g, "c2")
            e = np.array([abs(r["c2"] - r["c2_truth"]) / r["c2_truth"] for r in g if "c2" in r])
            rel_sd = _median([dict(x=r["c2_std"] / r["c2_truth"]) for r in g if "c2" in r], "x")
            out.append(f"| {cell[0]} | {cell[1]} | {cell[2]:g} | {tag} | {meth} | {len(g)} | "
                       f"{100 * rms:.1f} / {100 * mx:.1f} % | "
                       f"{100 * np.mean(e <= 0.05) if e.size else np.nan:.0f} / "
                       f"{100 * np.mean(e <= 0.15) if e.size else np.nan:.0f} % | {100 * rel_sd:.1f} % | "
                       f"{' / '.join(_zrms(g, k) for k in keys)} | {' / '.join(_cover(g, k) for k in keys)} | "
                       f"{100 * _mean(g, 'acc_rmse_rel'):.1f} % / {100 * _mean(g, 'acc_cover'):.0f} % |")
    return "\n".join(out)


def bias(before: list[dict], after: list[dict]) -> str:
    """Per cell and method, before and after: the z mean (estimate - truth) /
    std of c0, c2, the entry and exit speed and the depth (0 for an unbiased
    estimate) with the 95 % coverage, the median c0 std, and the smallest
    eigenvalue of the speeds' correlation matrix the track's fit was handed
    (min / median over the shots; rows written before session 10 have none)."""
    cells: dict = {}
    for tag, rows in (("before", before), ("after", after)):
        for r in rows:
            cells.setdefault((r["scenario"], r["layout"], r["noise"], r["method"], tag), []).append(r)
    out = ["| scenario | layout | noise | method | run | shots | speeds' correlation, min eigenvalue (min / median) | "
           "c0 z mean / cover | c2 | entry speed | exit speed | depth | c0 std median (m/s^2) |",
           "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for key in sorted(cells, key=lambda k: (k[:4], k[4] != "before")):
        g = cells[key]
        eig = [r["corr_eig_min"] for r in g if "corr_eig_min" in r]
        zs = []
        for name in ("c0", "c2", "entry_speed", "exit_speed", "penetration_depth"):
            ok = [r for r in g if np.isfinite(r.get(name, np.nan)) and np.isfinite(r.get(name + "_truth", np.nan))]
            z = np.array([(r[name] - r[name + "_truth"]) / r[name + "_std"] if r[name + "_std"] > 0 else np.nan
                          for r in ok])
            zs.append(f"{np.nanmean(z):+.2f} / {100 * np.mean(np.abs(z) <= 1.96):.0f} %" if ok else "-")
        out.append(f"| {key[0]} | {key[1]} | {key[2]:g} | {key[3]} | {key[4]} | {len(g)} | "
                   + (f"{min(eig):.3g} / {np.median(eig):.3g}" if eig else "-") + " | " + " | ".join(zs)
                   + f" | {_median(g, 'c0_std'):.0f} |")
    return "\n".join(out)


def _upgrade(row: dict) -> dict:
    """Rows written before the entry speed became the fit's, or before the
    track's depth became :func:`magfilter.mechanics.track_depth`'s: the same
    numbers under their present names (the old ``track_depth``, the last
    valid sample's x whether at rest or not, is ``last_sample_depth``; the
    library's, ``track_depth_written`` where the row has it, is
    ``track_depth``, whose std is that sample's, ``last_sample_depth_std``)."""
    if "entry_speed_fit" in row:
        row["entry_speed_track"], row["entry_speed_track_std"] = row["entry_speed"], row["entry_speed_std"]
        row["entry_speed_track_truth"] = row["entry_speed_truth"]
        row["entry_speed"], row["entry_speed_std"] = row.pop("entry_speed_fit"), row.pop("entry_speed_fit_std")
    if "track_depth" in row and "last_sample_depth" not in row:
        for end in ("", "_std", "_truth"):
            row["last_sample_depth" + end] = row.pop("track_depth" + end)
        if "track_depth_written" in row:
            written = row.pop("track_depth_written")
            row.update(track_depth=written, track_depth_truth=row["last_sample_depth_truth"],
                       track_depth_std=row["last_sample_depth_std"] if np.isfinite(written) else np.nan)
    return row


def _load(spec: str) -> list[dict]:
    """Rows of a JSON file; ``FILE@OLD:NEW`` renames method OLD of that file
    (rows written when it was the default under another configuration)."""
    path, _, ren = spec.partition("@")
    old, _, new = ren.partition(":")
    rows = [_upgrade(r) for r in json.loads(Path(path).read_text())]
    for r in rows:
        if ren and r["method"] == old:
            r["method"] = new
    return rows


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=20)
    p.add_argument("--stop-seeds", type=int, default=10)
    p.add_argument("--stop-layouts", default="ten", help="comma-separated layouts of the sand_stop shots")
    p.add_argument("--stop-noise", default="0.001", help="comma-separated noise levels of the sand_stop shots")
    p.add_argument("--stop-first-seed", type=int, default=0, help="first seed of the sand_stop shots")
    p.add_argument("--out", help="markdown file to write (rows beside it as .json)")
    p.add_argument("--noise", default="0.001,0.01", help="comma-separated noise levels of the sand_poncelet shots")
    p.add_argument("--methods", default="rts,graph", help="comma-separated smoothers")
    p.add_argument("--no-variants", action="store_true", help="skip the differentiation variants")
    p.add_argument("--cells", default="", help="comma-separated scenario:layout:noise cells to run "
                   "(default: every cell)")
    p.add_argument("--rows", nargs="+", help="re-tabulate existing JSON files of rows instead of running "
                   "(FILE@OLD:NEW renames method OLD of that file)")
    p.add_argument("--before", nargs="+", help="JSON rows of an earlier run: print a before / after table "
                   "against the rows of this run (or of --rows); FILE@OLD:NEW renames method OLD of that file")
    p.add_argument("--before-methods", default="", help="comma-separated methods of the --before rows to keep "
                   "(default: all)")
    p.add_argument("--before-seeds", type=int, default=None, help="keep the --before rows of seeds below this "
                   "(default: all): to pair them with a run of fewer seeds")
    p.add_argument("--rest-kept", type=float, default=None, help="ms the rest model keeps moving after the track "
                   "comes to rest (trajectory.REST_KEPT, default its value); the methods are then named METHOD-keptXms")
    p.add_argument("--free-law", action="store_true",
                   help="also the rows of the law's free fit on the same tracks (the law before session 18's "
                        "physical-law rule), written beside --out as <out>_free.json: tabulate with --rows, or --before against the rows)")
    p.add_argument("--law-covariance", default="noise", choices=("noise", "posterior"),
                   help="the drag law's and the track depth's covariance (default noise: law_noise.install(), the "
                        "measurement noise's alone, and the rows then carry the posterior's too, *_std_posterior; "
                        "posterior: the library's)")
    args = p.parse_args(argv)
    if args.law_covariance == "noise":
        law_noise.install()
    if args.rest_kept is not None:
        trajectory.REST_KEPT = 1e-3 * args.rest_kept
    if args.rows:
        rows = [r for f in args.rows for r in _load(f)]
        # the same shot and method from two files counts once
        rows = list({(r["scenario"], r["layout"], r["noise"], r["seed"], r["method"]): r for r in rows}.values())
    else:
        noises = [float(x) for x in args.noise.split(",") if x.strip()]
        methods = tuple(m for m in args.methods.split(",") if m)
        jobs = [("sand_stop", lay, float(noise), s, methods, False) for noise in args.stop_noise.split(",")
                for s in range(args.stop_first_seed, args.stop_first_seed + args.stop_seeds)
                for lay in args.stop_layouts.split(",") if lay]
        jobs += [("sand_poncelet", lay, noise, s, methods, lay == "ten" and s < 10 and not args.no_variants)
                 for noise in noises for s in range(args.seeds) for lay in ("ten", "eight")]
        if args.cells:
            want = {tuple(c.split(":")) for c in args.cells.split(",")}
            jobs = [j for j in jobs if (j[0], j[1], f"{j[2]:g}") in want]
        rows, free = [], [] if args.free_law else None
        t0 = time.perf_counter()
        for i, job in enumerate(jobs):
            got = one(*job, free_law=free)
            if args.rest_kept is not None:
                for r in got:
                    r["method"], r["rest_kept_ms"] = f"{r['method']}-kept{args.rest_kept:g}ms", args.rest_kept
            rows += got
            print(f"[{i + 1}/{len(jobs)}] {job[:4]} {time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)
            if args.out:
                Path(args.out).with_suffix(".json").write_text(json.dumps(rows, indent=1, default=float))
                if free is not None:
                    Path(args.out[: -len(Path(args.out).suffix)] + "_free.json").write_text(
                        json.dumps(free, indent=1, default=float))
    text = table(rows) + "\n\n### Coverage with Wilson's 95 % interval (hits / shots)\n\n" + coverage(rows)
    post = ("c0", "c2", "entry_speed", "penetration_depth", "track_depth")
    if any(r.get(k + "_std_posterior") is not None for r in rows for k in post):
        text += ("\n\nThe same shots with the smoother's posterior's stds (the law's fit before session 17; "
                 "a row without them has the posterior's already):\n\n" + coverage(rows, "_posterior", post))
    if args.before:
        keep = {m for m in args.before_methods.split(",") if m}
        before = [r for f in args.before for r in _load(f)
                  if (not keep or r["method"] in keep) and (args.before_seeds is None or r["seed"] < args.before_seeds)]
        before = list({(r["scenario"], r["layout"], r["noise"], r["seed"], r["method"]): r for r in before}.values())
        text = ("### Before / after\n\n" + compare(before, rows) + "\n\nBias and coverage:\n\n" + bias(before, rows)
                + "\n\n" + text)
    print(text)
    if args.out:
        Path(args.out).write_text("# Penetration mechanics: Monte Carlo (benchmarks/mechanics.py)\n\n" + text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
