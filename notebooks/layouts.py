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
# # Sensor layouts: six, eight, ten or twelve triaxial sensors
#
# The AFRL report compared 6, 8, 10 and 12 triaxial sensors on a complex
# manoeuvre (8 at the corners of the observation volume preferred, 10 most
# accurate).  Here the same comparison with the filters, on the built-in
# `complex_manoeuvre` scenario at 0.1 % noise and three noise seeds, sampled
# at 25 kHz to keep the notebook quick.  The committed campaign
# (`benchmarks/results/campaign_layouts.md`) runs it at full rate.

# %%
import dataclasses
import warnings

import matplotlib.pyplot as plt
import numpy as np

from magfilter.estimators import run_method
from magfilter.evaluate import track_errors
from magfilter.layouts import layout_box, load_layout
from magfilter.scenario import load_scenario, simulate

warnings.simplefilter("ignore")
scenario = dataclasses.replace(load_scenario("complex_manoeuvre"), sample_rate=25e3)
LAYOUTS = ("six", "eight", "ten", "twelve")
METHODS = ("ukf", "rts")

# %% tags=["parameters"]
# noise seeds per layout (the test suite runs the notebook with one)
SEEDS = 3

# %%
rmse = {m: {lay: [] for lay in LAYOUTS} for m in METHODS}
for lay in LAYOUTS:
    coils = load_layout(lay)
    for seed in range(SEEDS):
        shot = simulate(scenario, coils, noise=0.001, seed=seed)
        for m in METHODS:
            rmse[m][lay].append(track_errors(shot, run_method(shot, m))["pos_rmse_mm"])
    print(f"{lay:>7}: {len(coils) // 3:2d} sensors, box {layout_box(lay)} m, "
          + ", ".join(f"{m} {np.mean(rmse[m][lay]):.3f} mm" for m in METHODS))

# %%
fig, ax = plt.subplots(figsize=(6, 3.5), constrained_layout=True)
x = np.arange(len(LAYOUTS))
for i, m in enumerate(METHODS):
    vals = [np.mean(rmse[m][lay]) for lay in LAYOUTS]
    ax.bar(x + 0.4 * i - 0.2, vals, width=0.4, label=m)
    for xi, v in zip(x, vals):
        ax.annotate(f"{v:.2f}", (xi + 0.4 * i - 0.2, v), ha="center", va="bottom", fontsize=8)
ax.set_xticks(x, [f"{lay}\n({len(load_layout(lay)) // 3} sensors)" for lay in LAYOUTS])
ax.set_ylabel("position RMSE inside the array (mm)")
ax.set_title(f"complex manoeuvre, 0.1 % noise, mean of {SEEDS} seeds")
ax.legend(frameon=False)
fig.savefig("layouts.png", dpi=100)

# %%
# more sensors give more information: the twelve-sensor array must beat the six
assert np.mean(rmse["rts"]["twelve"]) < np.mean(rmse["rts"]["six"])
