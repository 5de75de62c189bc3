"""The false-alarm rate of the graph's bootstrap source test (``graph._null_test``)
at its 0.999 level, without thousands of point-dipole shots.

The rule: on a point dipole the multipole is (falsely) chosen where the score
``s`` exceeds the 0.999 quantile of ``g chi^2_h`` moment-matched to ``B``
(24) bootstrap draws of it, **and** the one-step ``c_3`` (over its std, ``z``)
lies more than 3.29 of the draws' std from their mean.  Two ways to its rate:

- ``mc``: semianalytic.  The score is a quadratic form of the five one-step
  shape coefficients; with ``z`` the first of them, ``s = z^2 + Q`` exactly,
  and under a Gaussian step ``z`` and ``Q`` are independent.  The observed
  shot and its ``B`` draws are drawn from the same null (the bootstrap exact)
  with ``s = a z^2 + sum_j b_j w_j^2`` (``a``, ``b``: the null's shape; the
  test is scale-free, so ``a = b = 1``, chi^2_5, stands for every null that is
  a multiple of the model's covariance), and the rule applied: the
  procedure's rate from its finite ``B`` and its moment-matched quantile, to
  the Monte Carlo's binomial error.  Whatever the score's null, the rate is at
  most ``P(|dev| > 3.29)``, which for a normal ``z`` is exactly
  ``2 t_{B-1}.sf(3.29 / sqrt(1 + 1/B))``.
- ``pool``: a point-dipole shot's bootstrap with many draws (``N``, not 24):
  the draws' ``(s, z)`` written out; the c_3 part's normality, the
  moment-matched fit's tail (fraction over its 0.9 / 0.99 quantiles), and the
  rule's rate in that shot's bootstrap world: each draw in turn the
  "observed" shot, the null ``K`` random ``B``-subsets of the others; and
  ``mc``'s rate at the pool's shape (``a`` = z's variance, the rest of the
  score's mean shared by the four others).

Usage: python benchmarks/source_null_tail.py mc [REPS]
       python benchmarks/source_null_tail.py pool NOISE START SEED DRAWS [--jsonl FILE]
       python benchmarks/source_null_tail.py analyse FILE [K]
"""

import json
import sys
import time
import warnings

import numpy as np
from scipy.stats import chi2, kurtosis, shapiro, skew, t

sys.path.insert(0, __file__.rsplit("/", 1)[0])

from magfilter.estimators import common

warnings.simplefilter("ignore")
B = common.SOURCE_NULL_DRAWS
C3 = common.SOURCE_NULL_C3
LEVEL = 0.999


def rule(s_obs: np.ndarray, z_obs: np.ndarray, s_null: np.ndarray, z_null: np.ndarray) -> np.ndarray:
    """``graph._null_test``'s decision, vectorised: rows of ``s_null`` /
    ``z_null`` (each ``B`` draws) are the nulls of ``s_obs`` / ``z_obs``
    (``common.null_threshold`` and ``common.null_deviation``, row-wise)."""
    mean, var = s_null.mean(axis=1), s_null.var(axis=1, ddof=1)
    g, h = var / (2.0 * mean), 2.0 * mean ** 2 / var
    thr = g * chi2.ppf(LEVEL, h)
    dev = (z_obs - z_null.mean(axis=1)) / z_null.std(axis=1, ddof=1)
    return (s_obs > thr) & (np.abs(dev) > C3)


def mc(reps: int, a: float, b: tuple, rng: np.random.Generator, chunk: int = 200_000) -> tuple[int, int, int]:
    """Monte Carlo of the rule with ``s = a z^2 + sum b_j w_j^2``: (alarms,
    c3-part alarms, reps)."""
    hits = c3_hits = 0
    bb = np.asarray(b, float)
    done = 0
    while done < reps:
        n = min(chunk, reps - done)
        z = rng.standard_normal((n, B + 1)) * np.sqrt(a)
        w = rng.standard_normal((n, B + 1, bb.size))
        s = z ** 2 + np.einsum("nbk,k->nb", w ** 2, bb)
        zz = z / np.sqrt(a)
        hit = rule(s[:, 0], zz[:, 0], s[:, 1:], zz[:, 1:])
        dev = (zz[:, 0] - zz[:, 1:].mean(axis=1)) / zz[:, 1:].std(axis=1, ddof=1)
        hits += int(hit.sum())
        c3_hits += int((np.abs(dev) > C3).sum())
        done += n
    return hits, c3_hits, reps


def clopper(k: int, n: int, conf: float = 0.95) -> tuple[float, float]:
    """Two-sided Clopper-Pearson interval of a binomial rate."""
    from scipy.stats import beta

    lo = 0.0 if k == 0 else float(beta.ppf((1 - conf) / 2, k, n - k + 1))
    hi = 1.0 if k == n else float(beta.ppf(1 - (1 - conf) / 2, k + 1, n - k))
    return lo, hi


def main_mc(reps: int) -> None:
    rng = np.random.default_rng(20_261_225)
    exact = 2.0 * t.sf(C3 / np.sqrt(1.0 + 1.0 / B), B - 1)
    print(f"B = {B} draws, c3 limit {C3:.4f}: P(|dev| > limit) for a normal c3 = 2 t_{B - 1}.sf(limit / "
          f"sqrt(1 + 1/B)) = {exact:.3e} (an upper bound on the rule's rate, whatever the score's null)")
    print("| null's shape (s = a z^2 + sum b w^2) | mean of s | h of s | alarms / reps | rate | 95 % CI | "
          "c3 part alone |")
    print("|---|---|---|---|---|---|---|")
    # chi^2_5 (the score's asymptotic null; any multiple of it); c3 a larger / smaller share; fewer effective dof
    shapes = [(1.0, (1, 1, 1, 1)), (4.0, (1, 1, 1, 1)), (0.25, (1, 1, 1, 1)), (1.0, (4, 1, 0.25, 0.1)),
              (1.0, (0.1, 0.1, 0.1, 0.1)), (1.0, (10, 10, 10, 10))]
    for a, b in shapes:
        t0 = time.perf_counter()
        k, kc, n = mc(reps, a, b, rng)
        mean = a + sum(b)
        h = 2 * mean ** 2 / (2 * (a ** 2 + sum(x ** 2 for x in b)))
        lo, hi = clopper(k, n)
        print(f"| a {a:g}, b {', '.join(f'{x:g}' for x in b)} | {mean:g} | {h:.2f} | {k} / {n} | {k / n:.2e} | "
              f"{lo:.2e}-{hi:.2e} | {kc / n:.2e} | ({time.perf_counter() - t0:.0f} s)", flush=True)


def main_pool(noise: float, start: float, seed: int, draws: int, jsonl: str | None) -> None:
    """The graph on one process-model shot (``source_selection``'s ``pm``),
    its null forced (screen 0) with ``draws`` draws; the draws written."""
    from provenance import commit as provenance_commit
    from ukf_updates import make_shot

    from magfilter.estimators import graph, run_method

    got = []
    orig = graph.score_null

    def many(*args, **kw):
        kw["draws"] = draws
        out = orig(*args, **kw)
        got.append(out)
        return out

    graph.score_null = many
    common.SOURCE_NULL_SCREEN = 0.0
    shot = make_shot(start, noise, seed)
    t0 = time.perf_counter()
    tr = run_method(shot, "graph", {"seed": {"workers": 1}})
    sec = time.perf_counter() - t0
    if not got:
        print(f"no null ran ({tr.info.get('auto_source_model', 'no source test')})")
        return
    null = got[0]
    row = {"kind": "pm", "noise": noise, "start": start, "seed": seed, "draws": draws, "seconds": sec,
           "auto_source_score": tr.info["auto_source_score"],
           "auto_source_z": tr.info["auto_source_shape_c3"] / tr.info["auto_source_shape_c3_std"],
           "null_s": [float(x) for x in null[:, 0]], "null_z": [float(x) for x in null[:, 1]],
           "commit": provenance_commit()}
    line = json.dumps(row)
    if jsonl:
        with open(jsonl, "a") as fh:
            fh.write(line + "\n")
    print(f"pm {noise:g} {start:g} seed {seed}: {draws} draws in {sec:.0f} s")
    analyse([row])


def analyse(rows: list[dict], k_subsets: int = 2000) -> None:
    rng = np.random.default_rng(5)
    print("| shot | draws (finite) | s: mean, h | s over fitted 0.9 / 0.99 / 0.999 q (expected) | z: mean, std, skew, "
          "exc. kurtosis, Shapiro p | z dev > 2.58 / 3.29 (expected) | rule's rate (each draw observed, "
          f"{k_subsets} {B}-subsets) | draws with rate > 0 | the pool's shape (a = var z, b = the rest / 4): "
          "Monte Carlo rate, 95 % CI |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        s, z = np.array(r["null_s"]), np.array(r["null_z"])
        ok = np.isfinite(s) & np.isfinite(z)
        s, z = s[ok], z[ok]
        n = s.size
        m, v = s.mean(), s.var(ddof=1)
        g, h = v / (2 * m), 2 * m ** 2 / v
        over = [int(np.sum(s > g * chi2.ppf(p, h))) for p in (0.9, 0.99, 0.999)]
        dz = np.abs(z - z.mean()) / z.std(ddof=1)
        rates = np.zeros(n)
        for i in range(n):
            others = np.delete(np.arange(n), i)
            idx = np.array([rng.choice(others, B, replace=False) for _ in range(k_subsets)])
            rates[i] = rule(np.full(k_subsets, s[i]), np.full(k_subsets, z[i]), s[idx], z[idx]).mean()
        rate = rates.mean()
        a = float(z.var(ddof=1))
        b = max(m - a, 1e-6) / 4.0
        k, _, reps = mc(200_000, a, (b, b, b, b), np.random.default_rng(20_261_226))
        lo, hi = clopper(k, reps)
        print(f"| pm {r['noise']:g} {r['start']:g} m seed {r['seed']} | {n} | {m:.3g}, {h:.3g} | "
              f"{over[0]} / {over[1]} / {over[2]} ({0.1 * n:.1f} / {0.01 * n:.2f} / {0.001 * n:.2f}) | "
              f"{z.mean():.3g}, {z.std(ddof=1):.3g}, {skew(z):.2f}, {kurtosis(z):.2f}, {shapiro(z).pvalue:.2f} | "
              f"{int(np.sum(dz > 2.576))} / {int(np.sum(dz > C3))} ({0.01 * n:.2f} / {0.001 * n:.2f}) | "
              f"{rate:.2e} | {int(np.sum(rates > 0))} | a {a:.3g}, b {b:.3g}: {k / reps:.2e}, {lo:.1e}-{hi:.1e} |")


def main() -> None:
    args = sys.argv[1:]
    if args[0] == "mc":
        main_mc(int(args[1]) if len(args) > 1 else 2_000_000)
    elif args[0] == "pool":
        jsonl = args[args.index("--jsonl") + 1] if "--jsonl" in args else None
        main_pool(float(args[1]), float(args[2]), int(args[3]), int(args[4]), jsonl)
    else:
        with open(args[1]) as fh:
            rows = [json.loads(x) for x in fh if x.strip()]
        analyse(rows, int(args[2]) if len(args) > 2 else 2000)


if __name__ == "__main__":
    main()
