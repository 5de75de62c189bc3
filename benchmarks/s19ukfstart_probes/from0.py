"""The batch solve over the samples from the record's first (the pre-trigger and the weak stretch before the
trigger in the window), the offsets unknowns of the fit (prior std P noise deviations), at each attempt sample of
the whole-record scan, on the causal channel analysis of the samples so far.  Per cell: chi2/dof, position std,
error against the truth and position NEES (3 dof); '-' with the lowest cost where no solve was consistent."""
import sys
import warnings

import numpy as np

sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parents[1]))
import ukf_draws as D

from magfilter.campaign import array_region
from magfilter.config import load_config
from magfilter.data import Shot
from magfilter.estimators import trajectory as T
from magfilter.estimators.fluxfit import grown_box
from magfilter.preprocess import analyse_channels

warnings.simplefilter("ignore")


def main():
    cells = [tuple(map(int, c.split("d"))) for c in sys.argv[1].split(",")]
    prior = float(sys.argv[2]) if len(sys.argv) > 2 else 10.0
    cfg = load_config(overrides={"seed": {"workers": 1, "start_position_std": 1.0}, "ukf": {"offset_prior": prior}})
    print(f"prior {prior:g}\n| draw | end | from 0, offsets unknowns: chi2/dof / std mm / err mm / NEES |\n|---|---|---|")
    for seed, d in cells:
        shot = dict(D.draws(0.01, 0.7, seed, d + 1))[d]
        reg = np.flatnonzero(array_region(shot))
        whole = analyse_channels(shot)
        w = int(cfg.seed.init_window)
        for end in range(int(whole.trigger) + 2 * w - 1, min(reg[-1] + 1, shot.n_samples - 2), 16):
            m = end + 2
            ps = Shot(shot.time[:m], shot.voltage[:m], shot.coils, noise_std=shot.noise_std, source="p")
            ch = analyse_channels(ps)
            bs = T.BatchStart(cfg, offsets=True)
            bs._box = grown_box(ps)
            got = bs._solve_at(ps, ch, end, 0, offsets=True)
            if got is None:
                print(f"| {seed}d{d} | {end} | - |", flush=True)
                continue
            k0, x0, p0 = got[0]
            e = x0[:3] - shot.truth[k0, :3]
            print(f"| {seed}d{d} | {end} | {got[1]['init_chi2']:.2f} / {got[1]['init_position_std_m'] * 1e3:.2f} / "
                  f"{np.sqrt(e @ e) * 1e3:.2f} / {float(e @ np.linalg.solve(p0[:3, :3], e)):.2f} |", flush=True)


main()
