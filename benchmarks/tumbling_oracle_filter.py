"""The whole-record forward filter alone on tumbling late 1 % (issue #11, session 19; the channels of
``health.channels_of``, no first pass: the route of seeds 1, 3, 5), run again from its own start with one thing
changed per variant (as benchmarks/tumbling_oracle.py: truth, true_offsets, qd, opts), its own covariance only:
median position NEES, coverage, coverage within 60 samples of sample 361 (the largest moment acceleration), median
moment and moment-rate NEES (all, and there), RMSE mm and the gated channels.

    python benchmarks/tumbling_oracle_filter.py SEEDS VARIANTS_JSON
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
from magfilter.estimators.kalman import filter_options, run_filter
from magfilter.estimators.trajectory import filter_shot
from magfilter.evaluate import array_region

warnings.simplefilter("ignore")

def stats(shot, run, k0):
    reg = array_region(shot)
    err = run.x - shot.truth
    idx = np.flatnonzero(reg & run.processed & np.all(np.isfinite(run.x), axis=1))
    idx = idx[idx >= k0]
    fast = idx[np.abs(idx - 361) < 60]
    pos = block_nees(err, run.p, slice(0, 3))
    mom = block_nees(err, run.p, slice(6, 9))
    rate = block_nees(err, run.p, slice(9, 12))
    return (f"pos med {np.nanmedian(pos[idx]):5.2f} cov {np.mean(pos[idx] < CHI3_95):.2f} fast cov {np.mean(pos[fast] < CHI3_95):.2f} "
            f"| mom med {np.nanmedian(mom[idx]):5.2f} fast {np.nanmedian(mom[fast]):5.2f} | rate med {np.nanmedian(rate[idx]):5.2f} fast {np.nanmedian(rate[fast]):5.2f} "
            f"| rmse {1e3*np.sqrt(np.mean(np.sum(err[idx,:3]**2,1))):.2f} rej {int(np.nansum(run.rejected[idx]))}")

seeds = [int(s) for s in sys.argv[1].split(",")]
variants = json.loads(sys.argv[2]) if len(sys.argv) > 2 else {}
for seed in seeds:
    shot = make_shot("tumbling", "late", "clean", 0.01, seed)
    cfg = as_config({"seed": {"workers": 1}})
    run, qa, qd, ch = filter_shot(shot, cfg)
    k0 = run.k0
    print(f"seed {seed} start {k0}")
    print("  library        ", stats(shot, run, k0))
    fch = ch.with_offset_noise()
    # the same start, variants
    x0, p0 = run.x_prior[k0], run.p_prior[k0]
    tx0 = shot.truth[k0].copy()
    # truth start with library covariance
    opts = filter_options(cfg)
    tch = dataclasses.replace(ch, offset=np.zeros_like(ch.offset))
    tfch = tch.with_offset_noise()
    for name, v in variants.items():
        o = dict(opts)
        o.update(v.get("opts", {}))
        qdv = v.get("qd", qd)
        start = (k0, tx0 if v.get("truth") else x0, p0)
        use = tfch if v.get("true_offsets") else fch
        r = run_filter(shot, qa, qdv, start, use, **o)
        print(f"  {name:15s}", stats(shot, r, k0))
