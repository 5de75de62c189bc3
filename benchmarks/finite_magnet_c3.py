"""Why the graph's c3 is biased on afrl_projectile_long8 (issue 13).

1. Truncation alone: the multipole's coefficients fitted by least squares to
   the exact cylinder's field at the coils along the true pass (position and
   moment known), for several sets of orders.
2. The graph (``[model] source = "multipole"``, size not given) at a noise
   level, under configurations given as ``label '{json}'`` pairs: its c3, c5,
   and, over the array region, the moment magnitude's mean relative error and
   the mean position error.

Usage::

    python benchmarks/finite_magnet_c3.py [--noise 0.001] [label '{"graph": {...}}' ...]

Prints markdown.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
import warnings

import numpy as np
from scipy.optimize import least_squares

from magfilter import physics as ph
from magfilter.estimators import run_method
from magfilter.evaluate import array_region
from magfilter.scenario import load_scenario, simulate


def truncation(name: str) -> list[str]:
    sc = load_scenario(name)
    shot = simulate(sc, noise=0.0)
    length, diameter = float(sc.magnet[0, 0]), float(sc.magnet[0, 1])
    x, coils = shot.truth, shot.coils.position
    dist = np.min(np.linalg.norm(x[:, None, :3] - coils[None], axis=2), axis=1)
    ks = np.flatnonzero(dist < 0.6)[::5]
    exact = np.concatenate([ph.source_field(coils, x[k, :3], x[k, 6:9], "cylinder", (length, diameter)) for k in ks])
    norm = np.linalg.norm(exact, axis=1, keepdims=True)
    truth = ph.cylinder_multipole(length, diameter, 7)
    out = []
    for orders in ((3, 5), (3, 4, 5), (3, 5, 7), (3, 4, 5, 6, 7)):
        def res(c, orders=orders):
            p = np.zeros(6)
            for o, v in zip(orders, c):
                p[o - 2] = v * 0.01 ** (o - 1)
            model = np.concatenate([ph.source_field(coils, x[k, :3], x[k, 6:9], "multipole", p) for k in ks])
            return ((model - exact) / norm).ravel()

        sol = least_squares(res, np.zeros(len(orders)), method="lm")
        c3 = sol.x[0] * 0.01 ** 2
        out.append(f"| {name} | {', '.join(map(str, orders))} | {c3 * 1e6:.5g} / {truth[1] * 1e6:.5g} | "
                   f"{100 * (c3 / truth[1] - 1):+.2f} % | {np.sqrt(np.mean(sol.fun ** 2)):.2e} |")
    return out


def graph_rows(noise: float, configs: list[tuple[str, dict]]) -> list[str]:
    sc = load_scenario("afrl_projectile_long8")
    shot = simulate(sc, noise=noise)
    unsized = dataclasses.replace(shot, attrs={k: v for k, v in shot.attrs.items() if "magnet" not in k})
    truth = ph.cylinders_multipole(sc.magnet, 5, 0.0)
    region = array_region(shot)
    out = []
    for label, cfg in configs:
        cfg = {**cfg, "model": {"source": "multipole", **cfg.get("model", {})}}
        t0 = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            tr = run_method(unsized, "graph", cfg)
        i = tr.info
        v = tr.valid & region
        m = np.linalg.norm(tr.state[v, 6:9], axis=1) / np.linalg.norm(shot.truth[v, 6:9], axis=1)
        d = np.mean(tr.state[v, :3] - shot.truth[v, :3], axis=0) * 1e3
        rmse = 1e3 * np.sqrt(np.mean(np.sum((tr.state[v, :3] - shot.truth[v, :3]) ** 2, axis=1)))
        out.append(f"| {noise:g} | {label} | {i['shape_c3'] * 1e6:.5g} +- {i['shape_c3_std'] * 1e6:.2g} / "
                   f"{truth[1] * 1e6:.5g} | {100 * (i['shape_c3'] / truth[1] - 1):+.1f} % | "
                   f"{i['shape_c5'] * 1e12:.4g} / {truth[3] * 1e12:.4g} | {100 * np.mean(m - 1):+.3f} % | "
                   f"{d[0]:+.3f}, {d[1]:+.3f}, {d[2]:+.3f} | {rmse:.3f} | {time.perf_counter() - t0:.0f} |")
        print(out[-1], file=sys.stderr, flush=True)
    return out


def main(argv: list[str]) -> int:
    noise = 0.001
    if "--noise" in argv:
        i = argv.index("--noise")
        noise = float(argv[i + 1])
        argv = argv[:i] + argv[i + 2:]
    configs = [(argv[i], json.loads(argv[i + 1])) for i in range(0, len(argv) - 1, 2)] or [("default", {})]
    print("### Truncation alone: least squares of the field at the coils along the true pass\n")
    print("| shot | orders fitted | c3 (mm^2) fit / truth | c3 error | field residual (relative RMS) |")
    print("|---|---|---|---|---|")
    for name in ("afrl_projectile_long8", "afrl_projectile"):
        print("\n".join(truncation(name)))
    print("\n### The graph on afrl_projectile_long8 (multipole, size not given)\n")
    print("| noise | configuration | c3 (mm^2) est +- std / truth | c3 error | c5 (mm^4) est / truth | "
          "mean error of the moment magnitude (array region) | mean position error x, y, z (mm) | position RMSE (mm, array region) | s |")
    print("|---|---|---|---|---|---|---|---|---|")
    print("\n".join(graph_rows(noise, configs)))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
