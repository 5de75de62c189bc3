"""Oracles for the forward filter's over-confidence on tumbling late 1 % (issue #11, session 19):
the whole-record filter that fixedlag runs (its route: the first pass where needed, filter_shot's start and
far-field-corrected offsets), run again from the same start with one thing changed -- the true state at the
start (``truth``), the true (zero) offsets (``true_offsets``), q_dipole (``qd``), the update's options
(``opts``: iterations, update, gate), the offsets' std scaled in the noise and the consider term
(``offs_scale``) -- and per variant the filter's own covariance, the filter with the offsets' consider term
(from zero at the start, as before session 19), and fixedlag (the lag smoother with it), over the array
samples from the start: median position NEES, 95 % coverage (all, and within 60 samples of the fastest
rotation at 400), median moment NEES, position RMSE mm.  (The samples before the start that fixedlag
back-fills are not counted here.)

    python benchmarks/tumbling_oracle.py SEEDS BASE_CONFIG_JSON VARIANTS_JSON
    e.g. python benchmarks/tumbling_oracle.py 5,1,3 '{}' '{"same": {}, "truth": {"truth": 1}}'
"""
import dataclasses
import json
import os
import sys
import warnings

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from hard_records import make_shot
from tumbling_late_nees import CHI3_95, block_nees

from magfilter.config import as_config
from magfilter.estimators import kalman, smoothing
from magfilter.estimators.offsets import needs_first_pass, shot_channels
from magfilter.estimators.trajectory import filter_shot
from magfilter.evaluate import array_region

warnings.simplefilter("ignore")

def stats(shot, x, p, processed, k0):
    reg = array_region(shot)
    err = x - shot.truth
    idx = np.flatnonzero(reg & processed & np.all(np.isfinite(x), axis=1))
    idx = idx[idx >= k0]
    fast = idx[np.abs(idx - 400) < 60]
    pos = block_nees(err, p, slice(0, 3))
    mom = block_nees(err, p, slice(6, 9))
    return (f"pos {np.nanmedian(pos[idx]):5.2f} cov {np.mean(pos[idx] < CHI3_95):.2f} fast {np.mean(pos[fast] < CHI3_95):.2f} "
            f"mom {np.nanmedian(mom[idx]):5.2f} fast {np.nanmedian(mom[fast]):5.2f} rmse {1e3*np.sqrt(np.mean(np.sum(err[idx,:3]**2,1))):.2f}")

seeds = [int(s) for s in sys.argv[1].split(",")]
base = json.loads(sys.argv[2])
variants = json.loads(sys.argv[3])
for seed in seeds:
    shot = make_shot("tumbling", "late", "clean", 0.01, seed)
    cfgd = json.loads(json.dumps(base))
    cfgd.setdefault("seed", {})["workers"] = 1
    cfg = as_config(cfgd)
    ch, info = shot_channels(shot, cfg) if needs_first_pass(shot, cfg, "fixedlag") else (None, None)
    run, qa, qd, ch = filter_shot(shot, cfg, False, ch, info)
    k0 = run.k0
    fch = ch.with_offset_noise()
    lag = int(round(float(cfg.graph.lag) / 1e-5))
    x0, p0 = run.x_prior[k0], run.p_prior[k0]
    print(f"seed {seed} start {k0} offsets {ch.offset_kind}; start NEES pos {block_nees((x0-shot.truth[k0])[None], p0[None], slice(0,3))[0]:.1f}"
          f" mom {block_nees((x0-shot.truth[k0])[None], p0[None], slice(6,9))[0]:.1f}", flush=True)
    opts = kalman.filter_options(cfg)
    opts["source"] = run.source
    for name, v in variants.items():
        o = dict(opts)
        o.update(v.get("opts", {}))
        qdv, qav = v.get("qd", qd), v.get("qa", qa)
        use = fch
        if v.get("true_offsets"):
            use = dataclasses.replace(ch, offset=np.zeros_like(ch.offset)).with_offset_noise()
        if v.get("offs_scale"):
            use = dataclasses.replace(ch, offset_std=ch.offset_std * v["offs_scale"]).with_offset_noise()
        start = (k0, shot.truth[k0].copy() if v.get("truth") else x0, p0 * v.get("p0_scale", 1.0))
        r = kalman.run_filter(shot, qav, qdv, start, use, **o)
        cons = kalman.consider_path(r, shot, use, float(o["model_error"]), start=np.zeros((12, len(shot.coils))))
        pc = r.p.copy()
        if cons is not None:
            pc[k0:] += np.einsum("nic,c,njc->nij", cons[0], cons[1], cons[0])
        xs, ps = smoothing.fixed_lag_smooth(r, shot.time, qav, qdv, lag, cons)
        print(f"  {name:14s} filter {stats(shot, r.x, r.p, r.processed, k0)} | +consider {stats(shot, r.x, pc, r.processed, k0)}"
              f" | fixedlag {stats(shot, xs, ps, r.processed & np.isfinite(xs[:,0]), k0)}", flush=True)
