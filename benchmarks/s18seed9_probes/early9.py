import dataclasses
import sys
import warnings

import numpy as np

sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parents[1]))
import ukf_draws as D
import ukf_updates as U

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
        ok = reg & tr.valid & np.all(np.isfinite(tr.covariance[:, 0, :3]), axis=1) & np.all(np.isfinite(bnd[:, 0, :3]), axis=1)
        idx = np.flatnonzero(ok)
        e = tr.state[idx, :3] - shot.truth[idx, :3]
        P = tr.covariance[idx, :3, :3]
        nees = np.einsum("ni,ni->n", e, np.linalg.solve(P, e[..., None])[..., 0])
        bt = np.trace(bnd[idx, :3, :3], axis1=1, axis2=2)
        a = acc.setdefault(mode, [0, 0, 0, 0])
        a[0] += (e**2).sum()
        a[1] += bt.sum()
        a[2] += (nees < 7.815).sum()
        a[3] += idx.size
        v = np.flatnonzero(tr.valid)
        print(f"{mode} d{d}: n {idx.size} ratio {np.sqrt((e**2).sum()/bt.sum()):.3f} cov {np.mean(nees<7.815):.2f} nees {nees.mean():.2f} valid from {v[0] if v.size else '-'} | {str(tr.info.get('auto_smoother_passes',''))[:120]}", flush=True)
for name, a in acc.items():
    print(f"POOLED {name}: ratio {np.sqrt(a[0]/a[1]):.3f} cov {a[2]/a[3]:.3f} n {a[3]}")
