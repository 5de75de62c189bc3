"""The far-field route from a consistent fit: at each attempt sample, the batch solve with the offsets unknowns
(prior std P noise deviations, the existing offsets path); from its state, the far field the pre-trigger window
held (far_field_offsets, with its covariance); the solve again about the pre-trigger's offsets less that far
field, taken as exact.  Per cell: the offsets' error (rms over coils, noise deviations; the true offsets are 0)
before and after the correction, the refit's chi2/dof and position std, and the start's position NEES against the
truth (3 dof), for the refit and for the unknowns' fit."""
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
from magfilter.preprocess import analyse_channels, far_field_held, far_field_offsets

warnings.simplefilter("ignore")


def solve(cfg, shot, ch, end, lo, offsets):
    bs = T.BatchStart(cfg, offsets=True)
    bs._box = grown_box(shot)
    return bs._solve_at(shot, ch, end, lo, offsets=offsets)


def nees(got, truth):
    k0, x0, p0 = got[0]
    e = x0[:3] - truth[k0, :3]
    return float(e @ np.linalg.solve(p0[:3, :3], e)), float(np.sqrt(e @ e) * 1e3)


def main():
    cells = [tuple(map(int, c.split("d"))) for c in sys.argv[1].split(",")]
    prior = float(sys.argv[2]) if len(sys.argv) > 2 else 10.0
    cfg = load_config(overrides={"seed": {"workers": 1, "start_position_std": 1.0}, "ukf": {"offset_prior": prior}})
    print(f"prior {prior:g}\n| draw | end | unknowns' fit: std mm / err mm / NEES | far field held (dev) | offsets err rms"
          " before -> after (dev) | refit: chi2/dof / std mm / err mm / NEES |\n|---|---|---|---|---|---|")
    for seed, d in cells:
        shot = dict(D.draws(0.01, 0.7, seed, d + 1))[d]
        reg = np.flatnonzero(array_region(shot))
        whole = analyse_channels(shot)
        w = int(cfg.seed.init_window)
        for end in range(int(whole.trigger) + 2 * w - 1, min(reg[-1] + 1, shot.n_samples - 2), 16):
            m = end + 2
            ps = Shot(shot.time[:m], shot.voltage[:m], shot.coils, noise_std=shot.noise_std, source="p")
            ch = analyse_channels(ps)
            lo = max(int(ch.trigger), 0)
            got = solve(cfg, ps, ch, end, lo, True)
            if got is None:
                print(f"| {seed}d{d} | {end} | - | | | |", flush=True)
                continue
            n0, e0 = nees(got, shot.truth)
            cff = far_field_offsets(ps, ch, got[0][0], got[0][1], got[0][2])
            b = np.sqrt(np.mean((ch.offset / ch.noise) ** 2))
            a = np.sqrt(np.mean((cff.offset / ch.noise) ** 2))
            again = solve(cfg, ps, cff, end, lo, False)
            tail = "-" if again is None else (f"{again[1]['init_chi2']:.2f} / {again[1]['init_position_std_m'] * 1e3:.2f}"
                                              f" / {nees(again, shot.truth)[1]:.2f} / {nees(again, shot.truth)[0]:.2f}")
            print(f"| {seed}d{d} | {end} | {got[1]['init_position_std_m'] * 1e3:.2f} / {e0:.2f} / {n0:.2f} | "
                  f"{far_field_held(cff):.2f} | {b:.2f} -> {a:.2f} | {tail} |", flush=True)


main()
