"""The ratio to the Cramér-Rao bound over many process-model trajectories,
not one: per method, the mean and spread over trajectories.

A ratio of one trajectory (``bound_gap.py``: far 1 % seed 1) carries that
trajectory's own process-noise realisation; the bound is an average over
trajectories.  Here ``--seeds`` trajectories of ``ukf_updates.make_shot``,
``--draws`` noise draws on each (:func:`ukf_draws.draws`), every method run
on each draw (``run_method``, default configuration, the true ``q`` and
noise given, as ``ukf_draws.py``).  Per trajectory and method, pooled over
its draws inside the array: RMSE over the method's data-only bound
(``ukf_updates.BOUND_OF``; sqrt of summed squared position errors over the
summed bound traces), the same for the *oracle* of ``bound_gap.py`` (the
Kalman filter of the model linearised about the truth: its filter for ukf,
its fixed-lag smoother for fixedlag, its RTS smoother for rts), the 95 %
position coverage and the mean position NEES (3 expected) of the method's
own covariance.  For fixedlag also the coverage and NEES of the samples
before its filter's start (``info["init_sample"]``: the window fit's
samples, ``lead_fixed_lag``) and after it.

Then, per method, over the trajectories: mean, standard deviation, min and
max of each figure, and the pooled ratio over all trajectories and draws;
the method's RMSE over the oracle's on the same samples (the estimator's
own share of its ratio: the trajectory's share cancels).

Usage: python benchmarks/bound_many.py [--noises 0.001,0.01] [--starts 3.5,0.7]
[--seeds 0-9] [--draws 3] [--methods ukf,rts,fixedlag] [--jsonl FILE]

or, the tables again from the sums a run wrote: python benchmarks/bound_many.py
--from-jsonl FILE [--exclude 0.01:0.7:3,...] (trajectories left out: noise:start:seed)
"""

import argparse
import json
import time
import warnings

import numpy as np
import ukf_draws as D
import ukf_updates as U
from bound_gap import oracle

from magfilter.campaign import array_region
from magfilter.config import load_config
from magfilter.estimators import run_method
from magfilter.preprocess import analyse_channels

warnings.simplefilter("ignore")
CHI2_3_95 = 7.815


def seeds_of(text: str) -> list[int]:
    """``"0-9"`` or ``"1,4,7"``."""
    if "-" in text:
        a, b = map(int, text.split("-"))
        return list(range(a, b + 1))
    return [int(s) for s in text.split(",")]


def nees3(err: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """Position NEES of each sample: ``e^T P^-1 e`` (3 degrees of freedom)."""
    return np.einsum("ni,ni->n", err, np.linalg.solve(cov, err[..., None])[..., 0])


def one_draw(shot, methods, over, cfg, lag) -> dict:
    """Per method: summed squared errors, summed bound traces, the oracle's
    summed squared errors, coverage and NEES sums, over the draw's in-array samples."""
    ch = analyse_channels(shot)
    first = max(int(ch.trigger), 0)
    bnd = U.data_bounds(shot, cfg, first)
    n = shot.n_samples
    ofl, oll, _ = oracle(shot, shot.voltage, cfg, first, lag)
    ors = oracle(shot, shot.voltage, cfg, first, n)[1] if "rts" in methods else None
    orc = {"ukf": ofl, "fixedlag": oll, "rts": ors}
    fin = np.all(np.isfinite(bnd["filter"][:, 0, :3]), axis=1)
    region = array_region(shot)
    out = {}
    for m in methods:
        try:
            tr = run_method(shot, m, json.loads(json.dumps(over)))
        except Exception as err:     # an untracked draw: counted as such
            out[m] = {"failed": f"{type(err).__name__}: {err}"}
            continue
        b = bnd[U.BOUND_OF[m]]
        ok = region & tr.valid & fin & np.all(np.isfinite(tr.covariance[:, 0, :3]), axis=1)
        if not ok.any():
            out[m] = {"failed": "no valid in-array sample"}
            continue
        err = tr.state[ok, :3] - shot.truth[ok, :3]
        nees = nees3(err, tr.covariance[ok, :3, :3])
        bt = np.trace(b[ok, :3, :3], axis1=1, axis2=2)
        eo = orc[m][ok, :3] - shot.truth[ok, :3]
        rec = {"e2": float(np.sum(err ** 2)), "b": float(bt.sum()), "o2": float(np.sum(eo ** 2)),
               "n": int(ok.sum()), "inside": int(np.sum(nees < CHI2_3_95)), "nees": float(nees.sum())}
        if m == "fixedlag":
            k0 = int(tr.info.get("init_sample", 0))
            win = np.flatnonzero(ok) < k0
            for key, sel in (("win", win), ("filt", ~win)):
                rec[f"{key}_n"] = int(sel.sum())
                rec[f"{key}_inside"] = int(np.sum(nees[sel] < CHI2_3_95))
                rec[f"{key}_nees"] = float(nees[sel].sum())
                rec[f"{key}_e2"] = float(np.sum(err[sel] ** 2))
                rec[f"{key}_b"] = float(bt[sel].sum())
        out[m] = rec
    return out


def summarise(per_traj: list[dict], m: str, draws: int) -> list[str]:
    """Lines: over the trajectories, mean / std / min / max of each figure.

    The figures pool each trajectory's draws the method gave an in-array
    estimate for; the "draws" column says how many that is of those run
    (a failed draw is a hard one: the figures are over the rest).
    """
    got = [t[m] for t in per_traj if t.get(m) and t[m]["n"] > 0]
    run = draws * len(per_traj)
    used = run - sum(len(t.get(m, {}).get("failed", [])) for t in per_traj)
    if not got:
        return [f"| {m} | 0 | {used}/{run} | | | | | | | |"]
    r = np.array([np.sqrt(g["e2"] / g["b"]) for g in got])
    ro = np.array([np.sqrt(g["o2"] / g["b"]) for g in got])
    cov = np.array([g["inside"] / g["n"] for g in got])
    ne = np.array([g["nees"] / g["n"] for g in got])
    pooled = np.sqrt(sum(g["e2"] for g in got) / sum(g["b"] for g in got))
    pooled_o = np.sqrt(sum(g["o2"] for g in got) / sum(g["b"] for g in got))

    def f(a):
        return f"{a.mean():.2f} ± {a.std(ddof=1) if a.size > 1 else 0:.2f} ({a.min():.2f}-{a.max():.2f})"

    rm = np.array([np.sqrt(g["e2"] / g["o2"]) for g in got])
    lines = [f"| {m} | {len(got)} | {used}/{run} | {f(r)} | {pooled:.2f} | {f(ro)} | {pooled_o:.2f} | {f(rm)} | {f(cov)} | {f(ne)} |"]
    if m == "fixedlag":
        for key, label in (("win", "fixedlag, window samples"), ("filt", "fixedlag, filter samples")):
            gg = [g for g in got if g[f"{key}_n"] > 0]
            if not gg:
                continue
            rr = np.array([np.sqrt(g[f"{key}_e2"] / g[f"{key}_b"]) for g in gg])
            cc = np.array([g[f"{key}_inside"] / g[f"{key}_n"] for g in gg])
            nn = np.array([g[f"{key}_nees"] / g[f"{key}_n"] for g in gg])
            pr = np.sqrt(sum(g[f"{key}_e2"] for g in gg) / sum(g[f"{key}_b"] for g in gg))
            pc = sum(g[f"{key}_inside"] for g in gg) / sum(g[f"{key}_n"] for g in gg)
            lines.append(f"| {label} ({sum(g[f'{key}_n'] for g in gg)} samples, pooled coverage {pc:.3f}) | "
                         f"{len(gg)} | | {f(rr)} | {pr:.2f} | | | | {f(cc)} | {f(nn)} |")
    return lines


HEADER = ("| method | trajectories | draws with an estimate / run | RMSE / bound: mean ± sd (min-max) over trajectories | pooled | "
          "oracle / bound: mean ± sd (min-max) | oracle pooled | RMSE / oracle's RMSE | 95 % pos coverage | "
          "position NEES (3) |\n|---|---|---|---|---|---|---|---|---|---|")


def from_jsonl(path: str, exclude: str, methods: list[str]) -> None:
    """The summary tables from a run's ``--jsonl`` sums, less the trajectories ``exclude`` names."""
    out = {t for t in exclude.split(",") if t}
    cells = {}
    for ln in open(path):
        r = json.loads(ln)
        if f"{r['noise']:g}:{r['start']:g}:{r['seed']}" in out:
            continue
        cells.setdefault((r["noise"], r["start"], r["draws"]), []).append((r["seed"], r["sums"]))
    for (noise, start, draws), got in cells.items():
        seeds = [s for s, _ in got]
        print(f"\n### noise {noise:g}, start {start:g} m, trajectories {','.join(map(str, seeds))}, {draws} draws each"
              f"{' (left out: ' + exclude + ')' if exclude else ''}\n")
        print(HEADER)
        for m in methods:
            print("\n".join(summarise([a for _, a in got], m, draws)))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--noises", default="0.001,0.01")
    ap.add_argument("--starts", default="3.5,0.7")
    ap.add_argument("--seeds", default="0-9")
    ap.add_argument("--draws", type=int, default=3)
    ap.add_argument("--methods", default="ukf,rts,fixedlag")
    ap.add_argument("--config", default="{}", help="JSON overrides of the methods' configuration")
    ap.add_argument("--jsonl", default="", help="append each trajectory's sums to this file")
    ap.add_argument("--from-jsonl", default="", help="print the tables from this file's sums, run nothing")
    ap.add_argument("--exclude", default="", help="with --from-jsonl: noise:start:seed,... left out")
    args = ap.parse_args()
    if args.from_jsonl:
        from_jsonl(args.from_jsonl, args.exclude, args.methods.split(","))
        return
    over = json.loads(args.config)
    over.setdefault("seed", {})["workers"] = 1
    cfg = load_config(overrides={"seed": {"workers": 1}})
    methods = args.methods.split(",")
    sink = open(args.jsonl, "a") if args.jsonl else None
    t0 = time.perf_counter()
    tables = []
    for noise in map(float, args.noises.split(",")):
        for start in map(float, args.starts.split(",")):
            lag = U._lag(U.make_shot(start, noise, 0), cfg)
            per_traj = []
            for seed in seeds_of(args.seeds):
                acc = {}
                for d, shot in D.draws(noise, start, seed, args.draws):
                    for m, rec in one_draw(shot, methods, over, cfg, lag).items():
                        if "failed" in rec:
                            acc.setdefault(m, {}).setdefault("failed", []).append(d)
                            continue
                        a = acc.setdefault(m, {})
                        for k, v in rec.items():
                            a[k] = a.get(k, 0) + v
                for m in methods:
                    acc.setdefault(m, {"n": 0})
                    acc[m].setdefault("n", 0)
                per_traj.append(acc)
                line = ", ".join(f"{m} {np.sqrt(acc[m]['e2'] / acc[m]['b']):.2f} (oracle "
                                 f"{np.sqrt(acc[m]['o2'] / acc[m]['b']):.2f}, cov "
                                 f"{acc[m]['inside'] / acc[m]['n']:.2f})" if acc[m]["n"] else f"{m} untracked"
                                 for m in methods)
                print(f"  noise {noise:g} start {start:g} seed {seed}: {line} ({time.perf_counter() - t0:.0f} s)",
                      flush=True)
                if sink:
                    sink.write(json.dumps({"noise": noise, "start": start, "seed": seed, "draws": args.draws,
                                           "sums": acc}) + "\n")
                    sink.flush()
            lines = [f"\n### noise {noise:g}, start {start:g} m, trajectories {args.seeds}, {args.draws} draws each\n",
                     HEADER]
            for m in methods:
                lines += summarise(per_traj, m, args.draws)
            tables.append("\n".join(lines))
            print(tables[-1], flush=True)
    print(f"\n({time.perf_counter() - t0:.0f} s)\n")
    print("\n".join(tables))


if __name__ == "__main__":
    main()
