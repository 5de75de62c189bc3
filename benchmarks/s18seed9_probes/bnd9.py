import sys
import warnings

import numpy as np

sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parents[1]))
import ukf_updates as U

from magfilter.bounds import offset_bounds
from magfilter.campaign import array_region
from magfilter.config import load_config
from magfilter.physics import coil_voltages
from magfilter.preprocess import analyse_channels

warnings.simplefilter("ignore")
noise, start, seed = float(sys.argv[1]), float(sys.argv[2]), int(sys.argv[3])
cfg = load_config(overrides={"seed": {"workers": 1}})
qa, qd = cfg.model.q_accel, cfg.model.q_dipole
shot = U.make_shot(start, noise, seed)
ch = analyse_channels(shot)
first = int(ch.trigger)
reg = array_region(shot)
nz = shot.noise_std
known = U.data_bounds(shot, cfg, first)
print("trigger", first, "array", np.flatnonzero(reg)[[0, -1]], "pretrigger n", ch.n_pretrigger)
clean = shot.voltage  # noisy; use truth to get far field

cv = coil_voltages(shot.truth, shot.coils.position, shot.coils.axis, shot.coils.sensitivity)
npre = int(ch.n_pretrigger)
print(f"true far field in pretrigger (mean, dev): rms {np.sqrt(np.mean((cv[:npre].mean(0)/nz)**2)):.2f} max {np.max(np.abs(cv[:npre].mean(0)/nz)):.2f}")
print("peak |clean|/noise before trigger per sample (every 10):", np.round(np.max(np.abs(cv[:first+5]), axis=1)[::10] / nz[0], 2))
idx = np.flatnonzero(reg)
idx = idx[idx >= first]
def r(b):
    return np.sqrt(np.trace(b[idx, :3, :3], axis1=1, axis2=2).sum())
base = r(known["smoother"])
for lab, std, f0 in (("known from trigger", None, first), ("10dev from trigger", 10 * nz, first),
                     ("pre std from trigger", np.asarray(ch.offset_std), first),
                     ("10dev from 0", 10 * nz, 0), ("known from 0", 1e-6 * nz, 0), ("10dev from 34", 10*nz, 34)):
    b = known["smoother"] if std is None else offset_bounds(shot, qa, qd, std, f0)["smoother"]
    print(f"{lab}: sqrt(sum trace) ratio to known-from-trigger {r(b) / base:.3f}")
