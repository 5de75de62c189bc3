import sys
import warnings

import numpy as np

sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parents[1]))
import ukf_draws as D
import ukf_updates as U

from magfilter.campaign import array_region
from magfilter.config import load_config
from magfilter.estimators import run_method
from magfilter.preprocess import analyse_channels

warnings.simplefilter("ignore")
noise, start, seed, draws = float(sys.argv[1]), float(sys.argv[2]), int(sys.argv[3]), [int(v) for v in sys.argv[4].split(",")]
cfg = load_config(overrides={"seed": {"workers": 1}})
for d, shot in D.draws(noise, start, seed, max(draws) + 1):
    if d not in draws:
        continue
    ch = analyse_channels(shot)
    first = int(ch.trigger)
    bnd = U.data_bounds(shot, cfg, first)["smoother"]
    reg = array_region(shot)
    print(f"== d{d} trigger {first} npre {ch.n_pretrigger} array {np.flatnonzero(reg)[[0,-1]]}")
    for mode in ("trigger", "pretrigger"):
        tr = run_method(shot, "rts", {"seed": {"workers": 1}, "ukf": {"smoother_from": mode}})
        print(f" [{mode}] " + " | ".join(f"{k}: {str(tr.info.get(k,''))[:200]}" for k in ("auto_init", "auto_smoother_passes", "auto_smoother_offsets", "backward_samples", "backward_gated", "auto_offsets")))
        idx = np.flatnonzero(reg & tr.valid & np.isfinite(bnd[:, 0, 0]))
        for k in idx[::max(1, idx.size // 8)]:
            e = tr.state[k, :3] - shot.truth[k, :3]
            P = tr.covariance[k, :3, :3]
            print(f"    k {k} err {np.round(e*1e3,1)} sd {np.round(np.sqrt(np.diag(P))*1e3,1)} bnd {np.sqrt(np.trace(bnd[k,:3,:3]))*1e3:.1f} nees {e@np.linalg.solve(P,e):.1f}")
