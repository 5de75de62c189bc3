"""The source-model choice (``[model] source = "auto"``) on point-dipole and
finite-magnet shots: how often rts and the graph take the multipole, and
what that choice costs.

Two kinds of shot, each run with ``rts`` and ``graph`` at their defaults
(``auto``, the shot's magnet size not given):

- ``pm``: the process-model shots of ``benchmarks/ukf_updates.py``
  (:func:`ukf_updates.make_shot`: a point dipole, eight sensors, records
  starting 0.7 m or 3.5 m out), scored against the data-only smoothing bound
  (RMSE / bound, 95 % position coverage);
- ``fm``: the finite-magnet shots of ``benchmarks/finite_magnet.py``
  (magpylib-free exact cylinder fields over coil discs; the size removed
  from the shot), scored against the magnetic centre (position RMSE, 95 %
  coverage).

Each shot's row records the choice (``source_model``), the score statistic
and its threshold, and where the multipole's passes ran, the cost drop and
the criterion it was held to (``auto_source_cost_drop``,
``auto_source_drop_limit`` where the code has them).

- ``draws``: one process-model shot's motion (seed ``SEED``) with other
  noise draws (``default_rng(777000 + draw)``), to see the score's
  distribution on one motion.

- ``--lever L`` (fm): the graph's ``[graph] lever = L`` (session 17: ``shape``);
  the rows record the lever's fields and ``shape_c3``, ``shape_c4``.

- ``--screen P``: the graph's bootstrap null runs where the score exceeds
  chi^2's P quantile (``common.SOURCE_NULL_SCREEN``; 0: on every shot, to
  measure its calibration); the last table gives its p-values' rates.

Usage: python benchmarks/source_selection.py pm NOISE START FIRST LAST [--methods rts,graph] [--jsonl FILE]
       python benchmarks/source_selection.py fm SHOTS NOISES SEEDS [--rate HZ] [--lever L] [--methods rts,graph] [--jsonl FILE]
       python benchmarks/source_selection.py draws NOISE START SEED FIRST LAST [--methods rts,graph] [--jsonl FILE]
(SHOTS, NOISES, SEEDS comma-separated; prints one line per run and the summary tables; [--screen P] on each)
"""

import dataclasses
import json
import sys
import time
import warnings

import numpy as np
from scipy.stats import norm

sys.path.insert(0, __file__.rsplit("/", 1)[0])

from finite_magnet import magnetic_centre_truth
from provenance import commit as provenance_commit
from ukf_updates import BOUND_OF, data_bounds, make_shot

from magfilter.campaign import score
from magfilter.config import load_config
from magfilter.estimators import common, run_method
from magfilter.evaluate import track_errors
from magfilter.preprocess import analyse_channels
from magfilter.scenario import load_scenario, simulate

warnings.simplefilter("ignore")
KEYS = ("source_model", "auto_source_score", "auto_source_threshold", "auto_source_cost_drop",
        "auto_source_drop_limit", "auto_source_occam", "auto_source_log_bayes_factor", "auto_source_c3_z",
        "auto_source_c3_floor_z", "auto_source_null_threshold", "auto_source_null_mean", "auto_source_null_c3_z",
        "auto_source_shape_c3", "auto_source_shape_c3_std",
        "auto_source_null_draws", "auto_source_null_seconds", "auto_source_null_p", "auto_source_null_screen",
        "auto_source_model", "auto_lever", "lever_offset_m", "lever_offset_std_m", "lever_free_offset_m",
        "lever_free_offset_std_m", "lever_prior_m", "shape_c3", "shape_c4", "shape_c4_std")


def _info(tr) -> dict:
    out = {}
    for k in KEYS:
        v = tr.info.get(k)
        if v is not None:
            out[k] = v if isinstance(v, (str, int, float)) else float(v)
    return out


def pm_rows(noise: float, start: float, seeds: range, methods: list[str]):
    """Process-model shots (point dipole): one row per shot and method."""
    for seed in seeds:
        shot = make_shot(start, noise, seed)
        cfg = load_config(overrides={"seed": {"workers": 1}})
        ch = analyse_channels(shot)
        data = data_bounds(shot, cfg, max(int(ch.trigger), 0))
        for m in methods:
            t0 = time.perf_counter()
            row = {"kind": "pm", "noise": noise, "start": start, "seed": seed, "method": m}
            try:
                tr = run_method(shot, m, {"seed": {"workers": 1}})
            except Exception as err:          # a failure is a result
                yield {**row, "failed": str(err)}
                continue
            s = score(shot, tr, data[BOUND_OF[m]], time.perf_counter() - t0)
            yield {**row, "seconds": time.perf_counter() - t0,
                   **{k: s[k] for k in ("rmse_over_bound", "pos_rmse_mm", "pos_cov95", "nees") if k in s},
                   **_info(tr)}


def draw_rows(noise: float, start: float, seed: int, draws: range, methods: list[str]):
    """One motion (``make_shot``'s ``seed``), the noise drawn again: one row per draw and method."""
    base = make_shot(start, noise, seed)
    sigma = float(base.noise_std[0])
    clean = base.voltage - sigma * np.random.default_rng(10_000 + seed).standard_normal(base.voltage.shape)
    for d in draws:
        shot = dataclasses.replace(base, voltage=clean + sigma * np.random.default_rng(777_000 + d).standard_normal(
            clean.shape))
        cfg = load_config(overrides={"seed": {"workers": 1}})
        data = data_bounds(shot, cfg, max(int(analyse_channels(shot).trigger), 0))
        for m in methods:
            row = {"kind": "draws", "noise": noise, "start": start, "seed": seed, "draw": d, "method": m}
            try:
                tr = run_method(shot, m, {"seed": {"workers": 1}})
            except Exception as err:
                yield {**row, "failed": str(err)}
                continue
            s = score(shot, tr, data[BOUND_OF[m]], 0.0)
            yield {**row, **{k: s[k] for k in ("rmse_over_bound", "pos_rmse_mm", "pos_cov95") if k in s}, **_info(tr)}


def fm_rows(shots: list[str], noises: list[float], seeds: list[int], methods: list[str],
            rate: float | None = None, lever: str | None = None):
    """Finite-magnet shots (the size not given): one row per shot, noise, seed and method
    (``rate``: the scenario's sample rate replaced, Hz; ``lever``: the graph's ``[graph] lever``)."""
    for name in shots:
        sc = load_scenario(name)
        if rate is not None:
            sc = dataclasses.replace(sc, sample_rate=rate)
        for noise in noises:
            for seed in seeds:
                shot = simulate(sc, noise=noise, seed=seed)
                truth, _ = magnetic_centre_truth(shot, sc)
                ev = dataclasses.replace(shot, truth=truth)
                unsized = dataclasses.replace(shot, attrs={k: v for k, v in shot.attrs.items() if "magnet" not in k})
                for m in methods:
                    t0 = time.perf_counter()
                    row = {"kind": "fm", "shot": name, "noise": noise, "seed": seed, "method": m,
                           "rate": sc.sample_rate}
                    try:
                        cfg = {"model": {"source": "auto"}}
                        if lever is not None and m == "graph":
                            cfg["graph"] = {"lever": lever}
                            row["lever"] = lever
                        tr = run_method(unsized, m, cfg)
                    except Exception as err:
                        yield {**row, "failed": str(err)}
                        continue
                    e = track_errors(ev, tr)
                    yield {**row, "seconds": time.perf_counter() - t0, "pos_rmse_mm": e.get("pos_rmse_mm"),
                           "pos_cov95": e.get("pos_coverage95"), **_info(tr)}


def _groups(rows: list[dict]) -> dict:
    """Rows by (kind, noise, start or shot (and rate), method), in order of first appearance."""
    groups: dict = {}
    for r in rows:
        where = r.get("start", r.get("shot")) if "rate" not in r else f"{r['shot']} {r['rate'] / 1e3:g} kHz"
        groups.setdefault((r["kind"], r["noise"], where, r["method"]), []).append(r)
    return groups


def summary(rows: list[dict]) -> list[str]:
    """Per (kind, noise, start or shot, method): shots with a test, multipole choices, worst score."""
    out = ["| kind | noise | start / shot | method | shots tested | multipole chosen | score > threshold | "
           "max score | mean score | chosen: RMSE / bound or mm, coverage |",
           "|---|---|---|---|---|---|---|---|---|---|"]
    groups = _groups(rows)
    for (kind, noise, where, m), rs in groups.items():
        tested = [r for r in rs if "auto_source_score" in r]
        chosen = [r for r in tested if r.get("source_model") == "multipole"]
        over = [r for r in tested if r["auto_source_score"] > r["auto_source_threshold"]]
        sc = [r["auto_source_score"] for r in tested]
        err = "rmse_over_bound" if kind == "pm" else "pos_rmse_mm"
        cells = ", ".join(f"s{r.get('draw', r['seed'])}: {r.get(err, float('nan')):.3g} / {r.get('pos_cov95', float('nan')):.2f}"
                          for r in chosen)
        out.append(f"| {kind} | {noise:g} | {where} | {m} | {len(tested)}/{len(rs)} | {len(chosen)} | {len(over)} | "
                   f"{max(sc) if sc else float('nan'):.3g} | {np.mean(sc) if sc else float('nan'):.3g} | {cells} |")
    return out


def null_summary(rows: list[dict]) -> list[str]:
    """The bootstrap test's calibration on the rows whose null ran: per
    (kind, noise, start or shot, method), how often the score's p under its
    fitted null, and the one-step c3's null deviation (two-sided normal),
    fall under each nominal level, and how often the decision (both at
    0.001) chose the multipole."""
    levels = (0.5, 0.1, 0.05, 0.01, 0.001)
    out = ["| kind | noise | start / shot | method | shots (null ran / all) | "
           + " | ".join(f"score p < {a:g}" for a in levels) + " | "
           + " | ".join(f"c3 p < {a:g}" for a in levels[1:]) + " | multipole chosen | null seconds (mean, max) |",
           "|---|---|---|---|---|" + "---|" * (2 * len(levels) - 1) + "---|---|"]
    groups = _groups(rows)
    for (kind, noise, where, m), rs in groups.items():
        ran = [r for r in rs if "auto_source_null_p" in r]
        if not ran:
            continue
        p = np.array([r["auto_source_null_p"] for r in ran])
        pc = 2.0 * norm.sf(np.abs([r["auto_source_null_c3_z"] for r in ran]))
        sec = [r["auto_source_null_seconds"] for r in ran]
        out.append(f"| {kind} | {noise:g} | {where} | {m} | {len(ran)}/{len(rs)} | "
                   + " | ".join(f"{int(np.sum(p < a))}" for a in levels) + " | "
                   + " | ".join(f"{int(np.sum(pc < a))}" for a in levels[1:]) + " | "
                   + f"{sum(r.get('source_model') == 'multipole' for r in rs)} | {np.mean(sec):.1f}, {max(sec):.1f} |")
    return out


def main() -> None:
    args = sys.argv[1:]
    methods = ["rts", "graph"]
    jsonl = None
    if "--methods" in args:
        methods = args[args.index("--methods") + 1].split(",")
    if "--jsonl" in args:
        jsonl = args[args.index("--jsonl") + 1]
    if "--screen" in args:
        # the chi^2 quantile over which the graph's bootstrap null runs (0: on every shot, to measure
        # the null's calibration; below the default screen the default keeps the dipole unasked)
        common.SOURCE_NULL_SCREEN = float(args[args.index("--screen") + 1])
    if args[0] == "pm":
        gen = pm_rows(float(args[1]), float(args[2]), range(int(args[3]), int(args[4])), methods)
    elif args[0] == "draws":
        gen = draw_rows(float(args[1]), float(args[2]), int(args[3]), range(int(args[4]), int(args[5])), methods)
    else:
        rate = float(args[args.index("--rate") + 1]) if "--rate" in args else None
        gen = fm_rows(args[1].split(","), [float(x) for x in args[2].split(",")],
                      [int(x) for x in args[3].split(",")], methods, rate,
                      args[args.index("--lever") + 1] if "--lever" in args else None)
    rows = []
    fh = open(jsonl, "a") if jsonl else None
    com = provenance_commit()
    for r in gen:
        r["commit"] = com
        rows.append(r)
        line = json.dumps(r)
        if fh:
            fh.write(line + "\n")
            fh.flush()
        print(line, flush=True)
    print("\n".join(summary(rows)))
    print("\n".join(null_summary(rows)))


if __name__ == "__main__":
    main()
