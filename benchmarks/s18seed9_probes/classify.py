import json
import sys
import warnings

import numpy as np

sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parents[1]))
import ukf_draws as D

from magfilter.campaign import array_region
from magfilter.config import load_config
from magfilter.estimators.fluxfit import determined_samples, flux_problem
from magfilter.preprocess import analyse_channels

warnings.simplefilter("ignore")
cfg = load_config(overrides={"seed": {"workers": 1}})
fails = {}
for f in sys.argv[1].split(","):
    for l in open(f):
        r = json.loads(l)
        if r["noise"] == 0.01 and r["seed"] <= 9:
            fails[(r["start"], r["seed"])] = {m: v.get("failed", []) for m, v in r["sums"].items()}
for start in (3.5, 0.7):
    for seed in range(10):
        for d, shot in D.draws(0.01, start, seed, 3):
            ch = analyse_channels(shot)
            reg = np.flatnonzero(array_region(shot))
            ok, snr = determined_samples(flux_problem(shot, ch), cfg.seed)
            det = np.flatnonzero(ok)
            inarr = det[(det >= reg[0]) & (det <= reg[-1])]
            fl = fails.get((start, seed), {})
            who = ",".join(m for m in ("ukf", "rts", "fixedlag") if d in fl.get(m, [])) or "-"
            print(f"{start} {seed} d{d}: trig {ch.trigger} array end {reg[-1]} snr peak {np.nanmax(snr):.1f} at {int(np.nanargmax(snr))} | determined {det.size}, in array {inarr.size} first {det[0] if det.size else '-'} | lost by: {who}", flush=True)
