"""Why the smoothers' 95 % bands are wide on the hard records: per-axis band
width against the error and against the smoothing Cramér-Rao bound.

For each shot and method: position RMSE, 95 % position coverage, mean
position NEES (3 when honest), and per axis x, y, z the ratios
``band / error`` (the RMS over the samples of the reported std over the
error's RMS), ``bound / error`` (the smoother bound's std, from
:func:`magfilter.bounds.bounds` on the true trajectory with the method's q
and the true noise) and ``band / bound``.  Samples inside the array.

Two kinds of shot:

- hard_records shots (``hard_records.make_shot``): the built-in scenarios,
  whose motion is deterministic (sines, a logistic turn);
- ``process_model`` shots drawn from the filters' own model
  (:func:`magfilter.scenario.simulate_process_model`, the default q, the
  eight-sensor box at 50 kHz from 1 m before it, 0.1 % noise): the model
  right, where the bands must be honest.

    python benchmarks/band_width.py [--cells S:START:FAULTS:NOISE,...]
        [--seeds 0,1,2] [--methods rts,graph] [--config JSON] [--tag T]
        [--process-seeds 12] [--first-pass-std-scale F]

``--first-pass-std-scale`` multiplies the first pass's offset std
(:func:`magfilter.estimators.offsets.first_pass_std`, one sample's noise)
in this process only: the switch that measures how much of the band that
std makes (the library is not changed).

Rows are appended to ``results/band_width.jsonl``; the table of all rows
goes to ``results/band_width.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import time
import warnings
from pathlib import Path

import numpy as np
from provenance import commit as provenance_commit

RESULTS = Path(__file__).parent / "results"
CELLS = ("complex_manoeuvre:far:clean:0.001,sand_target:late:offsets:0.001,complex_manoeuvre:far:all:0.01,"
         "straight_yaw:far:clean:0")


def process_shot(seed: int):
    """A shot drawn from the filters' own model (default q), 0.1 % noise."""
    from magfilter.campaign import PM_P0, PM_X0
    from magfilter.config import load_config
    from magfilter.layouts import load_layout
    from magfilter.scenario import simulate_process_model

    cfg = load_config()
    rate = 5e4
    x0 = PM_X0.copy()
    x0[0] = -1.0
    n = int(round(2.0 / x0[3] * rate))
    coils = load_layout("eight")
    shot = simulate_process_model(coils, np.arange(n) / rate, x0, PM_P0, cfg.model.q_accel, cfg.model.q_dipole,
                                  0.0, seed)
    sigma = 0.001 * float(np.max(np.ptp(shot.voltage, axis=0)))
    shot.voltage = shot.voltage + sigma * np.random.default_rng(10_000 + seed).standard_normal(shot.voltage.shape)
    shot.noise_std = np.full(len(coils), sigma)
    return shot


def measure(shot, method: str, overrides: dict) -> dict:
    """The row's figures for one method on one shot."""
    from magfilter.bounds import bounds
    from magfilter.estimators import run_method
    from magfilter.evaluate import array_region, track_errors
    from magfilter.models import state_scale

    cfg = json.loads(json.dumps(overrides))
    cfg.setdefault("seed", {})["workers"] = 1
    t0 = time.perf_counter()
    tr = run_method(shot, method, cfg)
    out = {"seconds": time.perf_counter() - t0}
    e = track_errors(shot, tr)
    out.update(rmse_mm=e.get("pos_rmse_mm", np.nan), coverage=e.get("pos_coverage95", np.nan),
               valid_frac=e["n_valid"] / max(e["n_region"], 1))
    ok = array_region(shot) & tr.valid
    if not ok.any():
        return out
    err = tr.state[ok, :3] - shot.truth[ok, :3]
    pc = tr.covariance[ok][:, :3, :3]
    erms = np.sqrt(np.mean(err ** 2, axis=0))
    band = np.sqrt(np.mean(np.einsum("nii->ni", pc), axis=0))
    out["nees"] = float(np.mean(np.einsum("ni,ni->n", err, np.linalg.solve(pc, err[..., None])[..., 0])))
    out["band_over_error"] = (band / erms).tolist()
    if shot.noise_std is not None:
        qa, qd = float(tr.info.get("q_accel", 1e6)), float(tr.info.get("q_dipole", 1e10))
        k0 = int(np.argmax(tr.valid))
        sc = state_scale(shot.truth[k0])
        _, sm = bounds(shot, qa, qd, np.diag((100.0 * sc) ** 2), k0)       # a diffuse prior at the first valid sample
        bound = np.sqrt(np.mean(np.einsum("nii->ni", sm[ok][:, :3, :3]), axis=0))
        out["bound_over_error"] = (bound / erms).tolist()
        out["band_over_bound"] = (band / bound).tolist()
    out["q"] = f"{tr.info.get('q_accel', '?')},{tr.info.get('q_dipole', '?')}"
    if "q_accel_axes" in tr.info:      # [graph] q_accel_select = axis: q_accel is their geometric mean
        out["q_accel_axes"] = [float(v) for v in tr.info["q_accel_axes"]]
    return out


def table(rows: list[dict]) -> str:
    """Markdown table of every row (x, y, z ratios as x/y/z)."""
    f3 = lambda v: "/".join(f"{x:.2f}" for x in v) if isinstance(v, list) else "-"  # noqa: E731
    lines = ["| shot | seed | method | config | tag | RMSE mm | coverage | NEES (3) | band/error x/y/z | "
             "bound/error x/y/z | band/bound x/y/z | commit |", "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        if "error" in r:
            lines.append(f"| {r['shot']} | {r['seed']} | {r['method']} | {r['config']} | {r.get('tag', '')} | "
                         f"{r['error'][:60]} | | | | | | {r['commit']} |")
            continue
        lines.append(f"| {r['shot']} | {r['seed']} | {r['method']} | {r['config']} | {r.get('tag', '')} | "
                     f"{r['rmse_mm']:.3g} | {r['coverage']:.3f} | {r.get('nees', np.nan):.3g} | "
                     f"{f3(r.get('band_over_error'))} | {f3(r.get('bound_over_error'))} | "
                     f"{f3(r.get('band_over_bound'))} | {r['commit']} |")
    return "\n".join(lines)


def main() -> None:
    import sys

    sys.path.insert(0, str(Path(__file__).parent))
    from hard_records import make_shot

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cells", default=CELLS, help="scenario:start:faults:noise, comma separated ('' for none)")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--methods", default="rts,graph")
    ap.add_argument("--config", default="{}")
    ap.add_argument("--tag", default="")
    ap.add_argument("--process-seeds", type=int, default=0, help="process-model shots 0..N-1 (0: none)")
    ap.add_argument("--first-pass-std-scale", type=float, default=1.0)
    ap.add_argument("--table-only", action="store_true")
    a = ap.parse_args()
    warnings.simplefilter("ignore")
    if a.first_pass_std_scale != 1.0:
        from magfilter.estimators import offsets

        one = offsets.first_pass_std
        offsets.first_pass_std = lambda ch: a.first_pass_std_scale * one(ch)
        a.tag = a.tag or f"first_pass_std x{a.first_pass_std_scale:g}"
    store = RESULTS / "band_width.jsonl"
    overrides = json.loads(a.config)
    config = json.dumps(overrides, sort_keys=True)
    commit = provenance_commit()
    jobs = [(cell, int(s)) for cell in filter(None, a.cells.split(",")) for s in a.seeds.split(",")]
    jobs += [("process_model", s) for s in range(a.process_seeds)]
    if not a.table_only:
        with store.open("a") as fh:
            for cell, seed in jobs:
                if cell == "process_model":
                    shot = process_shot(seed)
                else:
                    scen, start, fault, noise = cell.split(":")
                    shot = make_shot(scen, start, fault, float(noise), seed)
                for m in a.methods.split(","):
                    row = {"shot": cell, "seed": seed, "method": m, "config": config, "tag": a.tag, "commit": commit}
                    try:
                        row.update(measure(shot, m, overrides))
                    except Exception as ex:       # a failed run is a row too
                        row["error"] = f"{type(ex).__name__}: {ex}"
                    row["load"] = os.getloadavg()[0]
                    fh.write(json.dumps(row, default=float) + "\n")
                    fh.flush()
                    print(table([row]).splitlines()[-1], flush=True)
    rows = [json.loads(ln) for ln in store.read_text().splitlines()] if store.exists() else []
    (RESULTS / "band_width.md").write_text(
        "# Band width against error and bound\n\nWritten by `benchmarks/band_width.py` (see its docstring). "
        "Ratios per axis x/y/z over the samples inside the array; an honest band has band/error near 1 and "
        "NEES near 3.\n\n" + table(rows) + "\n")


if __name__ == "__main__":
    main()
