"""What the causal start's window determines at each attempt (the whole-record scan's attempt samples), per draw:
the batch solve (BatchStart._solve_at, the limit lifted so that a consistent fit's std is returned) on the causal
channel analysis of the samples so far, with (a) the pre-trigger's offsets exact (the Tracker's fit), (b) the true
offsets (0) exact, (c) the offsets unknowns about the pre-trigger's, prior std 1 noise deviation, (d) the same at
the default [ukf] offset_prior (10).  Per cell: chi2/dof of the lowest-cost solve, position std mm if consistent."""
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
COST = []
orig_cost = T.trajectory_cost


def cost_log(*a, **k):
    c = orig_cost(*a, **k)
    COST.append(c)
    return c


T.trajectory_cost = cost_log


def cell(cfg, shot, ch, end, lo, offsets):
    bs = T.BatchStart(cfg, offsets=True)
    bs._box = grown_box(shot)
    COST.clear()
    got = bs._solve_at(shot, ch, end, lo, offsets=offsets)
    low = min(COST) if COST else np.nan
    if got is None:
        return f"- ({low:.0f})"
    return f"{got[1]['init_position_std_m'] * 1e3:.2f} mm ({got[1]['init_chi2']:.2f})"


def main():
    cells = [tuple(map(int, c.split("d"))) for c in sys.argv[1].split(",")]
    base = {"seed": {"workers": 1, "start_position_std": 1.0}}
    cfg1 = load_config(overrides={**base, "ukf": {"offset_prior": 1.0}})
    cfg10 = load_config(overrides=base)
    print("| draw | end | trigger | (a) pre-trigger exact | (b) true offsets exact | (c) unknowns, prior 1 | "
          "(d) unknowns, prior 10 |\n|---|---|---|---|---|---|---|")
    for seed, d in cells:
        shot = dict(D.draws(0.01, 0.7, seed, d + 1))[d]
        reg = np.flatnonzero(array_region(shot))
        whole = analyse_channels(shot)
        w = int(cfg1.seed.init_window)
        for end in range(int(whole.trigger) + 2 * w - 1, min(reg[-1] + 1, shot.n_samples - 2), 16):
            m = end + 2
            ps = Shot(shot.time[:m], shot.voltage[:m], shot.coils, noise_std=shot.noise_std, source="p")
            ch = analyse_channels(ps)
            lo = max(int(ch.trigger), 0)
            z = ch.with_offsets(np.zeros_like(ch.offset), ch.offset_std, ch.offset_kind, "true (0)")
            row = [cell(cfg1, ps, ch, end, lo, False), cell(cfg1, ps, z, end, lo, False),
                   cell(cfg1, ps, ch, end, lo, True), cell(cfg10, ps, ch, end, lo, True)]
            print(f"| {seed}d{d} | {end} | {lo} | " + " | ".join(row) + " |", flush=True)


main()
