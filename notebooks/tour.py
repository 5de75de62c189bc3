# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # A quick tour of magfilter
#
# Simulate a shot through a sand target, track it with every method, compare
# them with the truth and with the Cramér-Rao bound, and write the shot report.
# (The shot is sampled at 25 kHz instead of the scenario's 100 kHz so that the
# slow per-sample baselines finish in seconds.)

# %%
import dataclasses
import warnings
from pathlib import Path

import numpy as np

from magfilter.bounds import bounds
from magfilter.estimators import run_method
from magfilter.estimators.seed import initial_state
from magfilter.evaluate import array_region, track_errors
from magfilter.io import write_shot, write_track
from magfilter.preprocess import analyse_channels
from magfilter.report import describe_shot, write_report
from magfilter.scenario import load_scenario, simulate

warnings.simplefilter("ignore")
out = Path("tour-output")
out.mkdir(exist_ok=True)

# %% [markdown]
# ## Simulate
# The built-in `sand_target` scenario: a 50-mm projectile decelerating and
# yawing through a 0.9-m sand bed inside ten triaxial sensors.

# %%
scenario = dataclasses.replace(load_scenario("sand_target"), sample_rate=25e3)
shot = simulate(scenario, noise=0.001, seed=1)
write_shot(shot, out / "shot.h5")
print(describe_shot(shot))

# %% [markdown]
# ## Track with each method
# The AFRL baselines (pointwise and whole-shot polynomial fits), the causal
# UKF, the RTS smoother and the factor graph.

# %%
tracks = {}
for method in ("pointwise", "polynomial", "ukf", "rts", "graph"):
    tracks[method] = run_method(shot, method)
    write_track(tracks[method], out / f"{method}.h5")

print(f"{'method':<11}{'valid':>9}{'pos RMSE mm':>13}{'att RMSE deg':>14}{'95 % coverage':>15}")
for method, tr in tracks.items():
    e = track_errors(shot, tr)
    print(f"{method:<11}{e['n_valid']:>4}/{e['n_region']:<4}{e.get('pos_rmse_mm', np.nan):>13.3f}"
          f"{e.get('att_rmse_deg', np.nan):>14.3f}{e.get('pos_coverage95', np.nan):>15.2f}")

# %% [markdown]
# ## Against the Cramér-Rao bound
# The posterior CRB for the smoother, from the same prior the filters start
# from: RMSE over the bound near 1 means the smoother extracts what the data hold.

# %%
ch = analyse_channels(shot)
k0, _, p0, _ = initial_state(shot, None, ch)
# the filter starts at k0; the smoothed track reaches back to the trigger
filt, smooth = bounds(shot, 1e6, 1e10, p0, k0, first=ch.trigger)
inside = array_region(shot) & tracks["rts"].valid
err = tracks["rts"].state[inside, :3] - shot.truth[inside, :3]
ratio = np.sqrt(np.mean(np.sum(err ** 2, 1)) / np.mean(np.trace(smooth[inside, :3, :3], axis1=1, axis2=2)))
print(f"rts position RMSE / smoother bound = {ratio:.2f}")
assert 0.5 < ratio < 3.0

# %% [markdown]
# ## Entry and exit attitude, and the report

# %%
for ev in ("entry", "exit"):
    e = tracks["rts"].events[ev]
    print(f"{ev}: t = {e['time'] * 1e3:.4f} ms, angle of attack {e['angle_of_attack']:.2f} "
          f"+- {1.96 * e['angle_of_attack_std']:.2f} deg (95 %)")
page = write_report(shot, [tracks[m] for m in ("pointwise", "ukf", "rts", "graph")], out / "report")
print("report:", page)
