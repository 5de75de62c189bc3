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
# # Bring your own data: a CSV of voltages and a TOML layout to a report
#
# A lab digitiser typically writes a CSV: a time column and one column per
# channel, named by the DAQ (`ai0`, `ai1`, ...), in mV.  The layout file
# says where each coil is and which record channel feeds it, with any
# polarity flips and amplifier gains.  Here we make such a record (from a
# simulation, so that we can check the answer), then treat it as a stranger's.

# %%
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np

from magfilter.importers import write_csv
from magfilter.layouts import load_layout
from magfilter.scenario import load_scenario, simulate

warnings.simplefilter("ignore")
work = Path("own-data")
work.mkdir(exist_ok=True)


def magfilter(*args):
    """The command line, as in a terminal."""
    r = subprocess.run([sys.executable, "-m", "magfilter", *map(str, args)], capture_output=True, text=True)
    print(r.stdout[-3000:], r.stderr[-2000:])
    assert r.returncode == 0
    return r


# %% [markdown]
# ## The layout: eight corner sensors, DAQ channel names, one coil wired backwards

# %%
corners = [(x, y, z) for x in (-0.5, 0.5) for y in (-0.25, 0.25) for z in (-0.25, 0.25)]
text = '''name = "lab"
description = "eight corner sensors on a 24-channel DAQ"
[record]
units = "mV"
[coil]
turns = 500
area = 2.0e-4
'''
for i, p in enumerate(corners):
    text += f"[[sensor]]\nposition = {list(p)}\nrecord = {[f'ai{3 * i + j}' for j in range(3)]}\n"
    if i == 5:
        text += "polarity = [1, 1, -1]   # s5z is wired backwards\n"
(work / "lab.toml").write_text(text.replace("'", '"'))
print((work / "lab.toml").read_text()[:400])

# %% [markdown]
# ## The record (made here from a simulation; a lab would have it already)

# %%
shot = simulate(load_scenario("straight_yaw"), load_layout(work / "lab.toml"), noise=0.001, seed=4)
channels = {f"ai{c}": shot.voltage[:, c] * 1e3 for c in range(len(shot.coils))}   # in mV
channels["ai7"][600:640] = np.nan                                                   # a dropout
write_csv(work / "record.csv", shot.time, channels, units="mV")
print((work / "record.csv").read_text()[:300])

# %% [markdown]
# ## Import, check the channels, track, report

# %%
magfilter("import", work / "record.csv", "--layout", work / "lab.toml", "--out", work / "shot.h5")
magfilter("info", work / "shot.h5")
magfilter("track", work / "shot.h5", "--method", "rts", "--out", work / "rts.h5", "--quiet")
magfilter("track", work / "shot.h5", "--method", "ukf", "--out", work / "ukf.h5", "--quiet")
magfilter("report", work / "shot.h5", work / "ukf.h5", work / "rts.h5", "--out", work / "report")

# %% [markdown]
# ## How close is it? (only possible because we made the record)

# %%
from magfilter.evaluate import track_errors
from magfilter.io import read_track

tr = read_track(work / "rts.h5")
e = track_errors(shot, tr)
print(f"rts: position RMSE {e['pos_rmse_mm']:.3f} mm inside the array, {e['n_valid']}/{e['n_region']} samples")
assert e["pos_rmse_mm"] < 1.0 and e["n_valid"] == e["n_region"]
