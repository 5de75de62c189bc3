"""Where the causal filter's (and fixedlag's) distance to the Cramér-Rao
bound comes from, on ``ukf_draws.py``'s process-model trajectories.

For each noise draw of a trajectory (:func:`ukf_draws.draws`), beside the
method's own track, an *oracle*: the Kalman filter of the model linearised
about the true trajectory (the true Jacobian ``H_k``, the measurement
``z_k - h(x_k) + H_k x_k``, the same ``F``, ``Q`` and noise the bound
uses, a diffuse prior at the trigger), and its fixed-lag smoother (RTS
over ``[graph] lag``; the whole-record RTS smoother at a lag reaching the
record's end).  That filter's covariance *is* the data-only filter
bound (:func:`magfilter.bounds.filter_bound`), so its error is what an
estimator that attains the bound makes on this trajectory.  It is run on

- the noisy record with the true offsets (zero): ``oracle``;
- the noise-free record: ``oracle, no noise``: the part of the error that
  is this trajectory's own process-noise realisation (a bias that no
  redraw of the measurement noise averages out; the bound holds it at its
  expectation over trajectories);
- the noisy record less the offsets the method subtracts (the
  pre-trigger's): ``oracle, method's offsets``.

Tables, pooled over the draws, inside the array (``campaign.array_region``),
in stretches of samples: RMSE over the bound (position, as ``campaign.score``),
per axis, for the method, the oracles and the method's difference from
the oracle; so a ratio splits into the trajectory's share (the oracle's)
and the estimator's own (its excess over the oracle).

Usage: python benchmarks/bound_gap.py [--noise 0.01] [--start 3.5]
[--seeds 1] [--draws 10] [--methods ukf,fixedlag] [--first-ms 1]
[--blocks 4] [--config JSON]
"""

import argparse
import json
import sys
import time
import warnings

import numpy as np
import ukf_draws as D
import ukf_updates as U

from magfilter.bounds import DIFFUSE, shot_information
from magfilter.campaign import array_region
from magfilter.config import load_config
from magfilter.estimators import run_method
from magfilter.physics import coil_voltages, jacobian_fast
from magfilter.preprocess import analyse_channels

warnings.simplefilter("ignore")


def oracle(shot, volt: np.ndarray, cfg, first: int, lag: int, offsets: tuple | None = None
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Kalman filter and fixed-lag smoother of the model linearised about
    the truth, from a diffuse prior at ``first`` (its mean the truth):
    (N, 12) estimates (SI), NaN before ``first``, filter then fixed-lag; and
    the filter's error covariance from the measurement noise alone (SI), the
    expectation over infinitely many noise draws of its error less the
    noise-free record's.  With ``offsets = (mean, std)`` (V), the channels'
    offsets are unknowns beside the state, with that prior (the
    pre-trigger's mean and std): its covariance is then the offsets-unknown
    bound (:func:`magfilter.bounds.offset_bounds`)."""
    f, q, _, s = shot_information(shot, cfg.model.q_accel, cfg.model.q_dipole)
    nc = len(shot.coils)
    na = 12 + (nc if offsets is not None else 0)
    if offsets is not None:
        fa = np.zeros((f.shape[0], na, na))
        fa[:, :12, :12] = f
        fa[:, 12:, 12:] = np.eye(nc)
        qa = np.zeros_like(fa)
        qa[:, :12, :12] = q
        f, q = fa, qa
    c = shot.coils
    h = jacobian_fast(shot.truth, c.position, c.axis, c.sensitivity) * s[None, None]
    if offsets is not None:
        h = np.concatenate([h, np.broadcast_to(np.eye(nc), (h.shape[0], nc, nc))], axis=2)
    hx = coil_voltages(shot.truth, c.position, c.axis, c.sensitivity)
    xt = shot.truth / s
    if offsets is not None:
        xt = np.concatenate([xt, np.zeros((xt.shape[0], nc))], axis=1)
    r = np.asarray(shot.noise_std, float) ** 2
    n = shot.n_samples
    xf = np.full((n, na), np.nan)
    pf = np.full((n, na, na), np.nan)
    xp = np.full((n, na), np.nan)
    pp = np.full((n, na, na), np.nan)
    x, p = xt[first].copy(), DIFFUSE * np.eye(na)
    pn = np.zeros((na, na))
    if offsets is not None:
        x[12:] = offsets[0]
        p[12:, 12:] = np.diag(np.asarray(offsets[1], float) ** 2)
        pn[12:, 12:] = p[12:, 12:]
    pnoise = np.full((n, na, na), np.nan)
    for k in range(first, n):
        if k > first:
            x = f[k - 1] @ x
            p = f[k - 1] @ p @ f[k - 1].T + q[k - 1]
            pn = f[k - 1] @ pn @ f[k - 1].T
        xp[k], pp[k] = x, p
        ok = np.isfinite(volt[k])
        hk = h[k][ok]
        y = volt[k][ok] - hx[k][ok] + hk @ xt[k]
        sk = hk @ p @ hk.T + np.diag(r[ok])
        g = np.linalg.solve(sk, hk @ p).T
        x = x + g @ (y - hk @ x)
        p = p - g @ hk @ p
        p = 0.5 * (p + p.T)
        a = np.eye(na) - g @ hk
        pn = a @ pn @ a.T + (g * r[ok]) @ g.T
        xf[k], pf[k], pnoise[k] = x, p, pn
    xl = np.full((n, na), np.nan)
    gains = [None] * n
    for k in range(first, n - 1):
        gains[k] = pf[k] @ f[k].T @ np.linalg.inv(pp[k + 1])
    if lag >= n - 1 - first:          # the whole-record RTS smoother: one backward pass
        xl[n - 1] = xf[n - 1]
        for k in range(n - 2, first - 1, -1):
            xl[k] = xf[k] + gains[k] @ (xl[k + 1] - xp[k + 1])
        return xf[:, :12] * s, xl[:, :12] * s, pnoise[:, :12, :12] * np.outer(s, s)
    for k in range(first, n):
        end = min(k + lag, n - 1)
        xs = xf[end]
        for j in range(end - 1, k - 1, -1):
            xs = xf[j] + gains[j] @ (xs - xp[j + 1])
        xl[k] = xs
    return xf[:, :12] * s, xl[:, :12] * s, pnoise[:, :12, :12] * np.outer(s, s)


class Pool:
    """Squared position errors (per axis) and bound diagonals pooled by sample."""

    def __init__(self, n: int):
        self.e2 = np.zeros((n, 3))
        self.b = np.zeros((n, 3))
        self.cnt = np.zeros(n)

    def add(self, ok: np.ndarray, err: np.ndarray, bound: np.ndarray) -> None:
        self.e2[ok] += err[ok] ** 2
        self.b[ok] += np.diagonal(bound[ok, :3, :3], axis1=1, axis2=2)
        self.cnt[ok] += 1

    def ratio(self, idx: np.ndarray) -> tuple[float, np.ndarray]:
        e, b = self.e2[idx].sum(axis=0), self.b[idx].sum(axis=0)
        return float(np.sqrt(e.sum() / b.sum())), np.sqrt(e / b)


def stretches(idx: np.ndarray, first_n: int, blocks: int) -> list[np.ndarray]:
    """The first ``first_n`` pooled samples, then ``blocks`` equal stretches of the rest."""
    out = [idx[:first_n]]
    out += [b for b in np.array_split(idx[first_n:], blocks) if b.size]
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--noise", type=float, default=0.01)
    ap.add_argument("--start", type=float, default=3.5)
    ap.add_argument("--seeds", default="1")
    ap.add_argument("--draws", type=int, default=10)
    ap.add_argument("--methods", default="ukf,fixedlag")
    ap.add_argument("--first-ms", type=float, default=1.0)
    ap.add_argument("--blocks", type=int, default=4)
    ap.add_argument("--config", default="{}", help="JSON overrides of the methods' configuration")
    args = ap.parse_args()
    over = json.loads(args.config)
    over.setdefault("seed", {})["workers"] = 1
    cfg = load_config(overrides={"seed": {"workers": 1}})
    methods = args.methods.split(",")
    lag = U._lag(U.make_shot(args.start, args.noise, 0), cfg)
    for seed in map(int, args.seeds.split(",")):
        t0 = time.perf_counter()
        base = U.make_shot(args.start, args.noise, seed)
        n = base.n_samples
        sig = base.noise_std[0]
        clean = base.voltage - sig * np.random.default_rng(10_000 + seed).standard_normal(base.voltage.shape)
        pools = {}
        per_draw = {}
        starts = {m: [] for m in methods}
        region = array_region(base)
        for d, shot in D.draws(args.noise, args.start, seed, args.draws):
            ch = analyse_channels(shot)
            first = max(int(ch.trigger), 0)
            bnd = U.data_bounds(shot, cfg, first)
            offs = np.asarray(ch.offset, float) if getattr(ch, "offset", None) is not None else 0.0
            ofl, oll, pnoise = oracle(shot, shot.voltage, cfg, first, lag)
            nfl, nll, _ = oracle(shot, clean, cfg, first, lag)
            mfl, mll, _ = oracle(shot, shot.voltage - offs, cfg, first, lag)
            pre = U.pretrigger_bounds(shot, cfg, ch, first)
            afl, all_, apn = oracle(shot, shot.voltage, cfg, first, lag, (offs, np.asarray(ch.offset_std, float)))
            fin = np.all(np.isfinite(bnd["filter"][:, 0, :3]), axis=1)
            for m in methods:
                try:
                    tr = run_method(shot, m, json.loads(json.dumps(over)))
                except Exception as err:       # counted and said: the tables are over the draws that ran
                    print(f"draw {d}: {m} failed ({type(err).__name__}: {err}); left out", file=sys.stderr)
                    continue
                ok = region & tr.valid & fin
                per_draw.setdefault(m, []).append(
                    (d, float(np.sqrt(np.sum((tr.state[ok, :3] - shot.truth[ok, :3]) ** 2)
                                      / np.sum(np.trace(bnd[U.BOUND_OF[m]][ok, :3, :3], axis1=1, axis2=2)))),
                     float(np.sqrt(np.sum(((ofl if m == "ukf" else oll)[ok, :3] - shot.truth[ok, :3]) ** 2)
                                   / np.sum(np.trace(bnd[U.BOUND_OF[m]][ok, :3, :3], axis1=1, axis2=2))))))
                print(f"  draw {d} {m}: {per_draw[m][-1][1]:.2f} (oracle {per_draw[m][-1][2]:.2f}) "
                      f"{time.perf_counter() - t0:.0f} s", flush=True)
                starts[m].append(int(np.flatnonzero(tr.valid)[0]) if tr.valid.any() else -1)
                b = bnd[U.BOUND_OF[m]]
                ofx, nfx, mfx = (ofl, nfl, mfl) if m == "ukf" else (oll, nll, mll)
                err = tr.state[:, :3] - shot.truth[:, :3]
                for key, e in ((m, err), ("oracle", ofx[:, :3] - shot.truth[:, :3]),
                               ("oracle, no noise", nfx[:, :3] - shot.truth[:, :3]),
                               ("oracle, method's offsets", mfx[:, :3] - shot.truth[:, :3]),
                               (f"{m} - oracle", tr.state[:, :3] - ofx[:, :3]),
                               (f"{m} own sigma^2 / bound", None),
                               ("oracle, expected over draws", None),
                               (f"{m}, from its filter's start", err),
                               ("oracle, from the method's filter's start", ofx[:, :3] - shot.truth[:, :3]),
                               (f"{m} / offsets-unknown bound", err),
                               ("oracle with offsets unknown / offsets-unknown bound",
                                (afl if m == "ukf" else all_)[:, :3] - shot.truth[:, :3]),
                               ("the same, expected over draws", None)):
                    pk = (m, key)
                    pools.setdefault(pk, Pool(n))
                    if "from" in key:
                        k0 = int(tr.info.get("init_sample", 0))
                        okk = ok & (np.arange(n) >= k0)
                        pools[pk].add(okk, e, b)
                    elif "offsets-unknown bound" in key or key.startswith("the same"):
                        if pre is None:
                            continue
                        if key.startswith("the same"):
                            if m != "ukf":
                                continue
                            e0 = oracle(shot, clean, cfg, first, lag, (np.zeros(len(shot.coils)),
                                                                        np.asarray(ch.offset_std, float)))[0]
                            pools[pk].e2[ok] += (e0[ok, :3] - shot.truth[ok, :3]) ** 2 + np.diagonal(
                                apn[ok, :3, :3], axis1=1, axis2=2)
                            pools[pk].b[ok] += np.diagonal(pre["filter"][ok, :3, :3], axis1=1, axis2=2)
                            pools[pk].cnt[ok] += 1
                        else:
                            pools[pk].add(ok, e, pre[U.BOUND_OF[m]])
                    elif key.startswith("oracle, expected"):
                        if m != "ukf":
                            continue
                        e0 = nfl[:, :3] - shot.truth[:, :3]
                        pools[pk].e2[ok] += e0[ok] ** 2 + np.diagonal(pnoise[ok, :3, :3], axis1=1, axis2=2)
                        pools[pk].b[ok] += np.diagonal(b[ok, :3, :3], axis1=1, axis2=2)
                        pools[pk].cnt[ok] += 1
                    elif e is None:
                        pools[pk].e2[ok] += np.diagonal(tr.covariance[ok, :3, :3], axis1=1, axis2=2)
                        pools[pk].b[ok] += np.diagonal(b[ok, :3, :3], axis1=1, axis2=2)
                        pools[pk].cnt[ok] += 1
                    else:
                        pools[pk].add(ok, e, b)
        print(f"\n### seed {seed}, noise {args.noise:g}, start {args.start:g} m, {args.draws} draws, lag {lag} "
              f"samples ({time.perf_counter() - t0:.0f} s)\n")
        x = base.truth[:, 0]
        for m in methods:
            if (m, m) not in pools:
                print(f"{m}: no tracked draw")
                continue
            idx = np.flatnonzero(pools[(m, m)].cnt > 0)
            first_n = int(round(args.first_ms * 1e-3 / float(np.median(np.diff(base.time)))))
            parts = stretches(idx, first_n, args.blocks)
            r = np.array([v[1] for v in per_draw[m]])
            ro = np.array([v[2] for v in per_draw[m]])
            print(f"{m}: per-draw RMSE / bound, RMS over {r.size} draws {np.sqrt(np.mean(r ** 2)):.2f} "
                  f"(median {np.median(r):.2f}); the oracle on the same samples {np.sqrt(np.mean(ro ** 2)):.2f} "
                  f"(median {np.median(ro):.2f})\n")
            print(f"{m}: first valid sample (median over draws) {int(np.median(starts[m]))}, array region "
                  f"{np.flatnonzero(region)[0]}-{np.flatnonzero(region)[-1]}; share of the summed bound "
                  + ", ".join(f"{pools[(m, m)].b[p].sum() / pools[(m, m)].b[idx].sum():.2f}" for p in parts)
                  + "\n")
            print("| estimate | all | " + " | ".join(f"{p[0]}-{p[-1]} ({x[p[0]]:+.2f}..{x[p[-1]]:+.2f} m)"
                                                     for p in parts) + " |")
            print("|---|---|" + "---|" * len(parts))
            for (mm, key), pool in pools.items():
                if mm != m:
                    continue
                tot, ax = pool.ratio(idx)
                cells = []
                for p in parts:
                    r, a = pool.ratio(p)
                    cells.append(f"{r:.2f} ({', '.join(f'{v:.2f}' for v in a)})")
                print(f"| {key} | {tot:.2f} ({', '.join(f'{v:.2f}' for v in ax)}) | " + " | ".join(cells) + " |")
            print()


if __name__ == "__main__":
    main()
