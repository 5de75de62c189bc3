"""The whole-record batch start (scan_start on shot_channels: the first pass's offsets) on the given late 1 % draws:
its sample, position std, error against the truth and position NEES (3 dof), and the first-pass offsets' error
(rms over coils, noise deviations; the true offsets are 0), beside the pre-trigger mean's."""
import sys
import warnings

import numpy as np

sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parents[1]))
import ukf_draws as D

from magfilter.config import load_config
from magfilter.estimators import trajectory as T
from magfilter.estimators.offsets import shot_channels
from magfilter.preprocess import analyse_channels

warnings.simplefilter("ignore")
cfg = load_config(overrides={"seed": {"workers": 1}})
print("| draw | start sample | std mm | error mm | NEES (3) | first-pass offsets err rms (dev) | pre-trigger mean's |"
      "\n|---|---|---|---|---|---|---|")
for c in sys.argv[1].split(","):
    seed, d = map(int, c.split("d"))
    shot = dict(D.draws(0.01, 0.7, seed, d + 1))[d]
    ch = shot_channels(shot, cfg)[0]
    pre = analyse_channels(shot)
    got = T.scan_start(shot, ch, cfg)
    fp = np.sqrt(np.mean((ch.offset / ch.noise) ** 2))
    pm = np.sqrt(np.mean((pre.offset / pre.noise) ** 2))
    if got is None:
        print(f"| {c} | - | | | | {fp:.2f} | {pm:.2f} |", flush=True)
        continue
    k0, x0, p0 = got[0]
    e = x0[:3] - shot.truth[k0, :3]
    print(f"| {c} | {k0} | {got[1]['init_position_std_m'] * 1e3:.2f} | {np.sqrt(e @ e) * 1e3:.2f} | "
          f"{float(e @ np.linalg.solve(p0[:3, :3], e)):.2f} | {fp:.2f} | {pm:.2f} |", flush=True)
