"""ukf (the causal Tracker) with ``[seed] start_offsets`` "pretrigger" (default) and "record", in one process, on
the process-model 1 % draws of ``bound_many.py`` (``ukf_draws.draws``) given as seed-draw pairs.

Per draw and mode: the causal start's sample, its position std and the start's position NEES (3 dof; inside
the 95 % ellipsoid or not: the seed's coverage), the in-array valid fraction, RMSE over the data-only filter
bound (``ukf_updates.BOUND_OF["ukf"]``, sqrt of summed squared errors over summed bound traces) and the 95 %
position coverage of the track's own covariance, over the in-array samples the track covers.  Then pooled over
the draws per mode.

Usage: python benchmarks/start_offsets_ab.py 4d0,9d0,... [noise] [start] [--jsonl FILE]
"""

import json
import sys
import warnings

import numpy as np
import ukf_draws as D
import ukf_updates as U

from magfilter.campaign import array_region
from magfilter.config import load_config
from magfilter.estimators import run_method
from magfilter.preprocess import analyse_channels

warnings.simplefilter("ignore")
CHI2_3_95 = 7.815
MODES = ("pretrigger", "record")


def one(shot, bound, mode: str) -> dict:
    """The figures of one draw under one mode."""
    region = array_region(shot)
    try:
        tr = run_method(shot, "ukf", {"seed": {"workers": 1, "start_offsets": mode}})
    except Exception as err:
        return {"failed": f"{type(err).__name__}: {str(err)[:80]}", "valid": 0.0}
    if "init_sample" not in tr.info or not tr.valid.any():
        return {"failed": str(tr.info.get("auto_undetermined", "no start"))[:80], "valid": 0.0}
    fin = np.all(np.isfinite(bound[:, 0, :3]), axis=1) & np.all(np.isfinite(tr.covariance[:, 0, :3]), axis=1)
    ok = region & tr.valid & fin
    k0 = int(tr.info["init_sample"])
    e0 = tr.state[k0, :3] - shot.truth[k0, :3]
    n0 = float(e0 @ np.linalg.solve(tr.covariance[k0, :3, :3], e0))
    rec = {"k0": k0, "std0_mm": 1e3 * float(tr.info.get("init_position_std_m", np.nan)), "nees0": n0,
           "ff": "start_offsets = record" in str(tr.info.get("auto_init", "")), "valid": float(ok.sum() / region.sum())}
    if ok.any():
        err = tr.state[ok, :3] - shot.truth[ok, :3]
        nees = np.einsum("ni,ni->n", err, np.linalg.solve(tr.covariance[ok, :3, :3], err[..., None])[..., 0])
        rec.update(e2=float(np.sum(err ** 2)), b=float(np.trace(bound[ok, :3, :3], axis1=1, axis2=2).sum()),
                   n=int(ok.sum()), inside=int(np.sum(nees < CHI2_3_95)), rmse_mm=1e3 * float(np.sqrt(np.mean(
                       np.sum(err ** 2, axis=1)))))
    return rec


def main() -> None:
    argv = sys.argv[1:]
    sink = None
    if "--jsonl" in argv:
        i = argv.index("--jsonl")
        sink = open(argv[i + 1], "a")
        argv = argv[:i] + argv[i + 2:]
    args = argv
    cells = [tuple(map(int, c.split("d"))) for c in args[0].split(",")]
    noise = float(args[1]) if len(args) > 1 else 0.01
    start = float(args[2]) if len(args) > 2 else 0.7
    cfg = load_config(overrides={"seed": {"workers": 1}})
    tot = {m: {"e2": 0.0, "b": 0.0, "n": 0, "inside": 0, "valid": 0.0, "starts": 0, "seed_in": 0} for m in MODES}
    print(f"noise {noise:g}, start {start:g} m; per draw: mode: start sample / std mm / start NEES / valid in array /"
          " RMSE over bound / coverage")
    for seed, d in cells:
        shot = dict(D.draws(noise, start, seed, d + 1))[d]
        ch = analyse_channels(shot)
        bound = U.data_bounds(shot, cfg, max(int(ch.trigger), 0))[U.BOUND_OF["ukf"]]
        line = []
        for m in MODES:
            r = one(shot, bound, m)
            t = tot[m]
            t["valid"] += r["valid"]
            if "failed" in r:
                line.append(f"{m}: none")
            else:
                t["starts"] += 1
                t["seed_in"] += int(r["nees0"] < CHI2_3_95)
                if "e2" in r:
                    for k in ("e2", "b", "n", "inside"):
                        t[k] += r[k]
                line.append(f"{m}: {r['k0']} / {r['std0_mm']:.2f} / {r['nees0']:.2f}{' (record)' if r['ff'] else ''}"
                            f" / {r['valid']:.2f} / " + (f"{np.sqrt(r['e2'] / r['b']):.2f} / {r['inside'] / r['n']:.3f}"
                                                         if "e2" in r else "- / -"))
            if sink:
                sink.write(json.dumps({"noise": noise, "start": start, "seed": seed, "draw": d, "mode": m, **r}) + "\n")
                sink.flush()
        print(f"{seed}d{d}: " + " | ".join(line), flush=True)
    k = len(cells)
    print("\n| mode | draws started | start NEES < 7.81 | mean in-array valid fraction | pooled RMSE / bound | "
          "pooled coverage |\n|---|---|---|---|---|---|")
    for m in MODES:
        t = tot[m]
        print(f"| {m} | {t['starts']}/{k} | {t['seed_in']}/{t['starts']} | {t['valid'] / k:.3f} | "
              + (f"{np.sqrt(t['e2'] / t['b']):.3f} | {t['inside'] / t['n']:.3f} |" if t["n"] else "- | - |"))


if __name__ == "__main__":
    main()
