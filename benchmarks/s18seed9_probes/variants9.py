import dataclasses
import json
import sys
import warnings

import numpy as np

sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parents[1]))
import ukf_draws as D
import ukf_updates as U

from magfilter.campaign import array_region
from magfilter.config import load_config
from magfilter.estimators import offsets, run_method
from magfilter.preprocess import analyse_channels

warnings.simplefilter("ignore")
noise, start, seed, m = float(sys.argv[1]), float(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
variants = json.loads(sys.argv[5])
cfg = load_config(overrides={"seed": {"workers": 1}})
decide = offsets.first_pass_offsets
def truth(shot, ch, cfg):
    got, _ = decide(shot, ch, cfg)
    return (dataclasses.replace(got, offset=np.zeros_like(got.offset), offset_std=offsets.first_pass_std(got)),
            {"auto_offsets": "true"})
acc = {}
for d, shot in D.draws(noise, start, seed, 3):
    ch = analyse_channels(shot)
    first = max(int(ch.trigger), 0)
    bnd = U.data_bounds(shot, cfg, first)[U.BOUND_OF[m]]
    reg = array_region(shot)
    for name, v in variants.items():
        offsets.first_pass_offsets = truth if v.pop("_true", False) else decide
        over = dict(v)
        over.setdefault("seed", {})["workers"] = 1
        try:
            tr = run_method(shot, m, json.loads(json.dumps(over)))
        except Exception as e:
            print(name, d, "FAILED", e)
            continue
        v["_true"] = offsets.first_pass_offsets is truth
        ok = reg & tr.valid & np.all(np.isfinite(tr.covariance[:, 0, :3]), axis=1) & np.all(np.isfinite(bnd[:, 0, :3]), axis=1)
        idx = np.flatnonzero(ok)
        e = tr.state[idx, :3] - shot.truth[idx, :3]
        P = tr.covariance[idx, :3, :3]
        nees = np.einsum("ni,ni->n", e, np.linalg.solve(P, e[..., None])[..., 0])
        bt = np.trace(bnd[idx, :3, :3], axis1=1, axis2=2)
        a = acc.setdefault(name, [0, 0, 0, 0])
        a[0] += (e**2).sum()
        a[1] += bt.sum()
        a[2] += (nees < 7.815).sum()
        a[3] += idx.size
        print(f"{name} d{d}: n {idx.size} ratio {np.sqrt((e**2).sum()/bt.sum()):.3f} cov {np.mean(nees<7.815):.2f} nees {nees.mean():.2f} | {tr.info.get('auto_smoother_offsets','')[:150]} | {tr.info.get('auto_offsets','')[:100]}", flush=True)
for name, a in acc.items():
    print(f"POOLED {name}: ratio {np.sqrt(a[0]/a[1]):.3f} cov {a[2]/a[3]:.3f} n {a[3]}")
