import dataclasses
import sys
import warnings

import numpy as np

sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parents[1]))
import ukf_draws as D
import ukf_updates as U
from pooled import add

from magfilter.campaign import array_region
from magfilter.config import load_config
from magfilter.estimators import run_method, trajectory, ukf
from magfilter.estimators.offsets import shot_channels
from magfilter.preprocess import analyse_channels

warnings.simplefilter("ignore")
noise, start, seed = float(sys.argv[1]), float(sys.argv[2]), int(sys.argv[3])
modes = sys.argv[4].split(",")
cfg = load_config(overrides={"seed": {"workers": 1}})
qa, qd = cfg.model.q_accel, cfg.model.q_dipole
orig = trajectory.extend_backward
def make(to):
    def ext(shot, ch, *a, **k):
        t = 0 if to == "zero" else int(ch.n_pretrigger) if to == "pre" else int(ch.trigger)
        return orig(shot, dataclasses.replace(ch, trigger=min(t, int(ch.trigger))), *a, **k)
    return ext
acc = {}
for d, shot in D.draws(noise, start, seed, 3):
    ch0 = analyse_channels(shot)
    first = max(int(ch0.trigger), 0)
    bnd = U.data_bounds(shot, cfg, first)["smoother"]
    reg = array_region(shot)
    for mode in modes:
        if mode == "oracle":
            ch, _ = shot_channels(shot, cfg)
            x, p, run = trajectory.trajectory_smooth(shot, ch, shot.truth.copy(), first, qa, qd, cfg, None, 1, offsets=True)
            class T:
                pass
            tr = T()
            tr.state, tr.covariance = x, p
            tr.valid = np.isfinite(x[:, 0])
            tr.info = {}
        else:
            ukf.extend_backward = make(mode)
            tr = run_method(shot, "rts", {"seed": {"workers": 1}})
            ukf.extend_backward = orig
        n, r, c, ne = add(acc, mode, shot, tr, bnd, reg)
        v = np.flatnonzero(tr.valid)
        print(f"{mode} d{d}: n {n} ratio {r:.3f} cov {c:.2f} nees {ne:.2f} valid from {v[0] if v.size else '-'} | {str(tr.info.get('auto_smoother_passes',''))[:120]}", flush=True)
for name, a in acc.items():
    print(f"POOLED {name}: ratio {np.sqrt(a[0]/a[1]):.3f} cov {a[2]/a[3]:.3f} n {a[3]}")
