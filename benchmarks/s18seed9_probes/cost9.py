import sys
import warnings

import numpy as np

sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parents[1]))
import ukf_draws as D
import ukf_updates as U

from magfilter.bounds import offset_bounds
from magfilter.campaign import array_region
from magfilter.config import load_config
from magfilter.estimators import run_method
from magfilter.estimators.kalman import whiten
from magfilter.estimators.offsets import shot_channels
from magfilter.estimators.trajectory import WEAK, _whitened_voltages, trajectory_cost
from magfilter.preprocess import analyse_channels

warnings.simplefilter("ignore")
noise, start, seed = float(sys.argv[1]), float(sys.argv[2]), int(sys.argv[3])
ndraws = int(sys.argv[4]) if len(sys.argv) > 4 else 3
cfg = load_config(overrides={"seed": {"workers": 1}})
qa, qd = cfg.model.q_accel, cfg.model.q_dipole
acc = {}
def add(name, e2, b):
    a = acc.setdefault(name, [0.0, 0.0])
    a[0] += e2
    a[1] += b
for d, shot in D.draws(noise, start, seed, ndraws):
    ch0 = analyse_channels(shot)
    first = max(int(ch0.trigger), 0)
    bnd = U.data_bounds(shot, cfg, first)["smoother"]
    nz = shot.noise_std
    b10 = offset_bounds(shot, qa, qd, 10 * nz, first)["smoother"]
    bpre = offset_bounds(shot, qa, qd, np.asarray(ch0.offset_std), first)["smoother"] if ch0.offset_std is not None else None
    reg = array_region(shot)
    tr = run_method(shot, "rts", {"seed": {"workers": 1}})
    ch, _ = shot_channels(shot, cfg)
    ok = reg & tr.valid & np.all(np.isfinite(tr.covariance[:, 0, :3]), axis=1) & np.all(np.isfinite(bnd[:, 0, :3]), axis=1)
    idx = np.flatnonzero(ok)
    e = tr.state[idx, :3] - shot.truth[idx, :3]
    for nm, bb in (("known", bnd), ("pre", bpre), ("10dev", b10)):
        if bb is None:
            continue
        add(nm, (e**2).sum(), np.trace(bb[idx, :3, :3], axis1=1, axis2=2).sum())
    # costs from the track's first valid sample
    f0 = int(np.argmax(tr.valid))
    z, mask = whiten(shot, ch)
    u = np.nan_to_num(np.asarray(tr.info.get("smoother_offset_V", np.zeros(len(nz))), float))
    # whiten subtracts ch.offset; the truth's offsets are zero: z_true = z + ch.offset/noise
    z_true = z + (ch.offset / ch.noise)[None]
    weak = np.ones(shot.n_samples, bool)
    weak[f0:] = np.max(np.abs(_whitened_voltages(shot, ch, shot.truth[f0:], None)), axis=1) < WEAK
    m = mask & ~weak[:, None]
    c_est = trajectory_cost(shot, ch, tr.state, f0, qa, qd, None, (z - (u / ch.noise)[None], m))
    c_tru = trajectory_cost(shot, ch, shot.truth, f0, qa, qd, None, (z_true, m))
    c_tru_estoff = trajectory_cost(shot, ch, shot.truth, f0, qa, qd, None, (z - (u / ch.noise)[None], m))
    c_est_trueoff = trajectory_cost(shot, ch, tr.state, f0, qa, qd, None, (z_true, m))
    offdev = (ch.offset + u) / ch.noise
    print(f"draw {d}: first {f0} channel-samples {int(m[f0:].sum())}; cost est {c_est:.1f}  truth {c_tru:.1f}  "
          f"truth w/ est offsets {c_tru_estoff:.1f}  est w/ true offsets {c_est_trueoff:.1f}; "
          f"est offsets rms {np.sqrt(np.mean(offdev**2)):.2f} dev (max {np.max(np.abs(offdev)):.2f}); first-pass offsets rms {np.sqrt(np.mean((ch.offset/ch.noise)**2)):.2f}; "
          f"pretrig raw rms {np.sqrt(np.mean((ch0.offset/ch0.noise)**2)):.2f}", flush=True)
    print("   ratios this draw:", {k: round(float(np.sqrt(v[0] / v[1])), 3) for k, v in acc.items()})
print("POOLED", {k: round(float(np.sqrt(v[0] / v[1])), 3) for k, v in acc.items()})
