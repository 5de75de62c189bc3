import sys
import warnings

import numpy as np

sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parents[1]))
import ukf_draws as D

from magfilter.campaign import array_region
from magfilter.estimators import run_method

warnings.simplefilter("ignore")
for seed in (4, 9):
    for d, shot in D.draws(0.01, 0.7, seed, 1):
        reg = np.flatnonzero(array_region(shot))
        tr = run_method(shot, "ukf", {"seed": {"workers": 1}})
        v = np.flatnonzero(tr.valid)
        print(f"seed {seed} d{d}: array end {reg[-1]}, ukf valid from {v[0] if v.size else '-'} | " + " | ".join(f"{k}: {str(tr.info[k])[:300]}" for k in tr.info if k in ("auto_init", "auto_start", "auto_start_cap", "init_sample", "init_position_std_m", "auto_undetermined")))
