"""The rts track's z RMS per state inside the target, under switches (issue 14).

For each shot (a scenario with a target, a layout, a noise level, a seed) and
each switch (a configuration override of rts), the track's
``(estimate - truth) / std`` of each of the 12 states over the samples where
the truth moves between the target planes, with the mechanics' estimates and
stds (c0, c2, entry / exit speed, depth).  A z RMS of 1 is an honest
covariance; below 1, the covariance is wider than the errors.

Usage::

    python benchmarks/track_z.py run SCENARIO LAYOUT NOISE FIRST-LAST SWITCHES.json ROWS.jsonl
    python benchmarks/track_z.py table ROWS.jsonl [...]

``SWITCHES.json`` is a JSON object (inline text) of switch name to a
configuration override (``{}``: the defaults); the name ``noest`` runs the
defaults with the shot's given noise std removed (the noise estimated from
the record).  Rows are appended to ``ROWS.jsonl``; ``table`` prints markdown.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
import warnings

import numpy as np

from magfilter.estimators import run_method
from magfilter.layouts import load_layout
from magfilter.scenario import load_scenario, simulate

STATES = ("x", "y", "z", "vx", "vy", "vz", "mx", "my", "mz", "dmx", "dmy", "dmz")
LAW = ("c0", "c2", "entry_speed", "exit_speed", "penetration_depth")


def one(sc, layout: str, noise: float, seed: int, name: str, cfg: dict) -> dict:
    """One shot under one switch: the row."""
    shot = simulate(sc, load_layout(layout), noise=noise, seed=seed)
    x = shot.truth
    use = dataclasses.replace(shot, noise_std=None) if name == "noest" else shot
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        tr = run_method(use, "rts", cfg or None, progress=False)
    inside = (x[:, 0] > sc.entry_x) & (x[:, 0] < sc.exit_x) & (np.linalg.norm(x[:, 3:6], axis=1) > 0) & tr.valid
    sd = np.sqrt(np.maximum(np.diagonal(tr.covariance, axis1=1, axis2=2), 0))
    z = (tr.state - x) / sd
    row = {"scenario": sc.name, "layout": layout, "noise": noise, "seed": seed, "variant": name,
           "seconds": time.perf_counter() - t0, "n_inside": int(inside.sum()),
           "z2_inside": np.mean(z[inside] ** 2, axis=0).tolist(),
           "err2_inside": np.mean((tr.state - x)[inside] ** 2, axis=0).tolist(),
           "q_accel": float(tr.info.get("q_accel", np.nan)), "q_dipole": float(tr.info.get("q_dipole", np.nan)),
           "info": {k: str(tr.info[k])[:200] for k in ("auto_q", "auto_q_dipole", "auto_noise_source",
                                                     "auto_offset_noise", "auto_model_error",
                                                     "auto_smoother_passes") if k in tr.info}}
    m = tr.mechanics or {}
    for k in LAW:
        if k in m:
            row[k], row[k + "_std"] = float(m[k]), float(m[k + "_std"])
    row["truth"] = {"c0": sc.c0, "c2": sc.drag, "entry_speed": float(np.linalg.norm(sc.velocity))}
    return row


def table(rows: list[dict]) -> str:
    """Markdown: per cell and switch, the states' z RMS inside the target and
    the law's z RMS (c0, c2, entry speed, depth where it stops), c2's 95 %
    interval coverage and relative error RMS."""
    groups: dict = {}
    for r in rows:
        groups.setdefault((r["scenario"], r["layout"], r["noise"], r["variant"]), []).append(r)
    out = ["| cell | switch | shots | q_accel, q_dipole (median) | z RMS inside: " + ", ".join(STATES)
           + " | z RMS c0 / c2 / entry / depth | c2 covered | c2 rel. err RMS |", "|---|---|---|---|---|---|---|---|"]
    for (scen, lay, noise, var), g in groups.items():
        z = np.sqrt(np.mean([r["z2_inside"] for r in g], axis=0))

        def zs(k: str) -> list:
            truth = [r["truth"].get(k, np.nan) if k != "penetration_depth" else np.nan
                     if r["scenario"] == "sand_poncelet" else np.log1p(
                         r["truth"]["c2"] * r["truth"]["entry_speed"] ** 2 / r["truth"]["c0"]) / (2 * r["truth"]["c2"])
                     for r in g]
            return [(r[k] - t) / r[k + "_std"] for r, t in zip(g, truth)
                    if k in r and r[k + "_std"] > 0 and np.isfinite(t)]

        def zl(k: str) -> str:
            v = zs(k)
            return f"{np.sqrt(np.mean(np.square(v))):.2f}" if v else "-"

        rel = [(r["c2"] - r["truth"]["c2"]) / r["truth"]["c2"] for r in g if "c2" in r]
        out.append(f"| {scen} {lay} {100 * noise:g} % | {var} | {len(g)} (s{min(r['seed'] for r in g)}-"
                   f"{max(r['seed'] for r in g)}) | {np.median([r['q_accel'] for r in g]):.2g}, "
                   f"{np.median([r['q_dipole'] for r in g]):.2g} | " + " ".join(f"{v:.2f}" for v in z)
                   + f" | {zl('c0')} / {zl('c2')} / {zl('entry_speed')} / {zl('penetration_depth')} | "
                   + f"{sum(abs(v) <= 1.96 for v in zs('c2'))}/{len(zs('c2'))} | "
                   + (f"{100 * np.sqrt(np.mean(np.square(rel))):.1f} %" if rel else "-") + " |")
    return "\n".join(out)


def main(argv: list[str]) -> int:
    if argv[:1] == ["table"]:
        rows = [json.loads(line) for f in argv[1:] for line in open(f) if line.strip()]
        print(table(rows))
        return 0
    scen, layout, noise, seeds, switches, out = argv[1:7]
    a, b = map(int, seeds.split("-"))
    sc = load_scenario(scen)
    for seed in range(a, b + 1):
        for name, cfg in json.loads(switches).items():
            row = one(sc, layout, float(noise), seed, name, cfg)
            with open(out, "a") as f:
                f.write(json.dumps(row) + "\n")
            print(name, seed, round(row["seconds"]), np.round(np.sqrt(row["z2_inside"]), 2), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
