"""One process-model trajectory of ``ukf_updates.py``, many noise draws:
what a cell's ratio to the bound says about a method, and what it says
about one draw.

A shot of ``ukf_updates.py`` (:func:`ukf_updates.make_shot`) is one
trajectory and one noise draw; after a late start a track holds 15-20
samples whose errors are correlated, so one shot is about one draw of its
error.  Here the trajectory of each seed is kept and the noise drawn again
(draw 0 is the benchmark's own, draws 1.. from ``default_rng(555 + d)``),
the whole method run on each (``run_method``, default configuration, the
true ``q`` and noise given as in ``ukf_updates.py``), and scored inside the
array against the data-only bound from the trigger (``BOUND_OF``), and
against the same bound with the DC offsets unknown beyond the pre-trigger's
std (:func:`ukf_updates.pretrigger_bounds`).  Per trajectory and method:
the benchmark draw's ratio, the RMS and median over the draws, mean 95 %
position coverage and NEES.  With ``--profile``, the error along the track
pooled over the draws, in ``--blocks`` stretches of samples: RMSE over each
bound, over the method's own sigma, the mean error vector (a bias shows
here) and the coverage.

Usage: python benchmarks/ukf_draws.py [--noise 0.01] [--start 3.5]
[--seeds 3,9] [--draws 40] [--methods ukf] [--profile] [--blocks 10]
[--true-offsets] [--config JSON]

``--config``: JSON overrides of the methods' configuration (e.g.
``'{"ukf": {"offset_states": "on"}}'``).

``--true-offsets``: the whole-record methods (rts, graph, fixedlag) get
the true DC offsets (zero) with the first pass's std
(:func:`magfilter.estimators.offsets.first_pass_std`) in place of the
first pass's decision (:func:`~magfilter.estimators.offsets.first_pass_offsets`):
what the offsets' choice costs on a trajectory.
"""

import argparse
import dataclasses
import time
import warnings

import numpy as np
import ukf_updates as U

from magfilter.campaign import array_region, score
from magfilter.config import load_config
from magfilter.estimators import run_method
from magfilter.preprocess import analyse_channels

warnings.simplefilter("ignore")


def draws(noise: float, start: float, seed: int, n: int):
    """The benchmark's shot of ``seed`` and ``n - 1`` more noise draws on its trajectory."""
    base = U.make_shot(start, noise, seed)
    sig = base.noise_std[0]
    clean = base.voltage - sig * np.random.default_rng(10_000 + seed).standard_normal(base.voltage.shape)
    for d in range(n):
        rng = np.random.default_rng(10_000 + seed) if d == 0 else np.random.default_rng(555 + d)
        yield d, dataclasses.replace(base, voltage=clean + sig * rng.standard_normal(clean.shape))


class Profile:
    """Squared errors, bounds and own covariances pooled over draws, by sample."""

    def __init__(self, n: int):
        self.cnt = np.zeros(n)
        self.err = np.zeros((n, 3))
        self.e2, self.b2, self.o2, self.s2, self.inside = (np.zeros(n) for _ in range(5))

    def add(self, shot, tr, bound, off) -> None:
        ok = array_region(shot) & tr.valid & np.all(np.isfinite(bound[:, 0, :3]), axis=1)
        for k in np.flatnonzero(ok):
            e = tr.state[k, :3] - shot.truth[k, :3]
            p = tr.covariance[k, :3, :3]
            self.cnt[k] += 1
            self.err[k] += e
            self.e2[k] += e @ e
            self.b2[k] += np.trace(bound[k, :3, :3])
            self.o2[k] += np.trace(off[k, :3, :3]) if off is not None else np.nan
            self.s2[k] += np.trace(p)
            self.inside[k] += float(e @ np.linalg.solve(p, e)) < 7.815

    def lines(self, x: np.ndarray, blocks: int) -> list[str]:
        idx = np.flatnonzero(self.cnt > 0)
        out = []
        for b in np.array_split(idx, min(blocks, idx.size)):
            c = self.cnt[b].sum()
            out.append(f"| {b[0]}-{b[-1]} | {x[b[0]]:+.3f} .. {x[b[-1]]:+.3f} | {int(c)} | "
                       f"{np.sqrt(self.e2[b].sum() / self.b2[b].sum()):.2f} | "
                       f"{np.sqrt(self.e2[b].sum() / self.o2[b].sum()):.2f} | "
                       f"{np.sqrt(self.e2[b].sum() / self.s2[b].sum()):.2f} | "
                       f"{np.sqrt(self.e2[b].sum() / c) * 1e3:.2f} | "
                       f"{', '.join(f'{v:+.2f}' for v in self.err[b].sum(axis=0) / c * 1e3)} | "
                       f"{self.inside[b].sum() / c:.2f} |")
        return out


PROFILE_HEADER = ("| samples | x (m) | estimates | RMSE / bound | RMSE / bound, offsets unknown | RMSE / own sigma | "
                  "RMSE mm | mean error mm (x, y, z) | 95 % pos coverage |\n|---|---|---|---|---|---|---|---|---|")
HEADER = ("| noise | start (m) | seed | method | tracked draws | benchmark draw: RMSE / bound | RMS over draws | "
          "median | RMS, offsets unknown | 95 % pos coverage (mean) | NEES (mean) |\n"
          "|---|---|---|---|---|---|---|---|---|---|---|")


def true_offsets() -> None:
    """Hand the whole-record methods the true offsets (zero) with the first
    pass's std, wherever the first pass would decide (``--true-offsets``)."""
    from magfilter.estimators import offsets

    decide = offsets.first_pass_offsets

    def truth(shot, ch, cfg):
        got, _ = decide(shot, ch, cfg)
        return (dataclasses.replace(got, offset=np.zeros_like(got.offset), offset_std=offsets.first_pass_std(got)),
                {"auto_offsets": "the true offsets (ukf_draws.py --true-offsets)"})

    offsets.first_pass_offsets = truth


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--noise", type=float, default=0.01)
    ap.add_argument("--start", type=float, default=3.5)
    ap.add_argument("--seeds", default="3,9")
    ap.add_argument("--draws", type=int, default=40)
    ap.add_argument("--methods", default="ukf")
    ap.add_argument("--profile", action="store_true")
    ap.add_argument("--blocks", type=int, default=10)
    ap.add_argument("--true-offsets", action="store_true")
    ap.add_argument("--config", default="{}", help="JSON overrides of the methods' configuration")
    args = ap.parse_args()
    if args.true_offsets:
        true_offsets()
    import json

    over = json.loads(args.config)
    over.setdefault("seed", {})["workers"] = 1
    cfg = load_config(overrides={"seed": {"workers": 1}})
    methods = args.methods.split(",")
    rows, profiles = [], []
    for seed in map(int, args.seeds.split(",")):
        got = {m: [] for m in methods}
        prof = dict.fromkeys(methods)
        t0 = time.perf_counter()
        for d, shot in draws(args.noise, args.start, seed, args.draws):
            ch = analyse_channels(shot)
            first = max(int(ch.trigger), 0)
            data = U.data_bounds(shot, cfg, first)
            pre = U.pretrigger_bounds(shot, cfg, ch, first)
            for m in methods:
                try:
                    tr = run_method(shot, m, json.loads(json.dumps(over)))
                except Exception:        # an untracked draw (no determined state): counted as such
                    continue
                b = data[U.BOUND_OF[m]]
                s = score(shot, tr, b, 0.0)
                if "rmse_over_bound" not in s:
                    continue
                off = pre[U.BOUND_OF[m]] if pre is not None else None
                s["ratio_offsets"] = score(shot, tr, off, 0.0).get("rmse_over_bound", np.nan) if off is not None \
                    else np.nan
                got[m].append((d, s))
                if args.profile:
                    prof[m] = prof[m] or Profile(shot.n_samples)
                    prof[m].add(shot, tr, b, off)
        for m in methods:
            r = np.array([s["rmse_over_bound"] for _, s in got[m]])
            ro = np.array([s["ratio_offsets"] for _, s in got[m]])
            own = next((f"{s['rmse_over_bound']:.2f}" for d, s in got[m] if d == 0), "untracked")
            cov = np.mean([s["pos_cov95"] for _, s in got[m]]) if r.size else np.nan
            nees = np.nanmean([s.get("nees", np.nan) for _, s in got[m]]) if r.size else np.nan
            rows.append(f"| {args.noise:g} | {args.start:g} | {seed} | {m} | {r.size}/{args.draws} | {own} | "
                        f"{np.sqrt(np.mean(r ** 2)) if r.size else np.nan:.2f} | "
                        f"{np.median(r) if r.size else np.nan:.2f} | "
                        f"{np.sqrt(np.nanmean(ro ** 2)) if r.size else np.nan:.2f} | {cov:.2f} | {nees:.1f} |")
            print(rows[-1], f"({time.perf_counter() - t0:.0f} s)", flush=True)
            if prof[m] is not None:
                x = U.make_shot(args.start, args.noise, seed).truth[:, 0]
                profiles.append((seed, m, prof[m].lines(x, args.blocks)))
    print("\n" + HEADER)
    print("\n".join(rows))
    for seed, m, lines in profiles:
        print(f"\nAlong the track, seed {seed}, {m}, pooled over the draws:\n")
        print(PROFILE_HEADER)
        print("\n".join(lines))


if __name__ == "__main__":
    main()
