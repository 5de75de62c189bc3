import dataclasses
import json
import sys
import warnings

import numpy as np

sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parents[1]))
import ukf_draws as D
import ukf_updates as U
from pooled import add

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
        n, r, c, ne = add(acc, name, shot, tr, bnd, reg)
        print(f"{name} d{d}: n {n} ratio {r:.3f} cov {c:.2f} nees {ne:.2f} | {tr.info.get('auto_smoother_offsets','')[:150]} | {tr.info.get('auto_offsets','')[:100]}", flush=True)
for name, a in acc.items():
    print(f"POOLED {name}: ratio {np.sqrt(a[0]/a[1]):.3f} cov {a[2]/a[3]:.3f} n {a[3]}")
