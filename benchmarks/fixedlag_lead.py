"""fixedlag's samples before its filter's start (the batch start's window,
``FilterRun.lead``), with and without :func:`magfilter.estimators.smoothing.lead_fixed_lag`
(session 14): per noise draw of a ``ukf_draws.py`` trajectory, fixedlag's
RMSE over the fixed-lag bound (``ukf_updates.data_bounds``) inside the array,
over all its samples, the window's samples before the filter's start
(``lead``) and the samples from it (``after``; the same in both runs).
"old" runs with ``lead_fixed_lag`` replaced by a no-op in this process: the
window's estimates conditioned on the samples up to the start only, as before.

Usage: python benchmarks/fixedlag_lead.py NOISE SEED DRAWS [START]
"""

import sys
import warnings

import numpy as np
import ukf_draws as D
import ukf_updates as U

from magfilter.campaign import array_region
from magfilter.config import load_config
from magfilter.estimators import run_method, smoothing
from magfilter.preprocess import analyse_channels

warnings.simplefilter("ignore")


def main() -> None:
    noise, seed, nd = float(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3])
    start = float(sys.argv[4]) if len(sys.argv) > 4 else 3.5
    cfg = load_config(overrides={"seed": {"workers": 1}})
    with_lead = smoothing.lead_fixed_lag
    ratios = {"old": [], "new": []}
    for d, shot in D.draws(noise, start, seed, nd):
        ch = analyse_channels(shot)
        b = U.data_bounds(shot, cfg, int(ch.trigger))["fixedlag"]
        out = []
        for key in ("old", "new"):
            smoothing.lead_fixed_lag = with_lead if key == "new" else (lambda *a, **k: None)
            tr = run_method(shot, "fixedlag", {"seed": {"workers": 1}})
            ok = array_region(shot) & tr.valid & np.all(np.isfinite(b[:, 0, :3]), axis=1)
            k0 = int(tr.info.get("init_sample", 0))
            lead = ok & (np.arange(shot.n_samples) < k0)
            e2 = np.sum((tr.state[:, :3] - shot.truth[:, :3]) ** 2, axis=1)
            tb = np.trace(b[:, :3, :3], axis1=1, axis2=2)

            def r(m):
                return np.sqrt(e2[m].sum() / tb[m].sum()) if m.any() else np.nan

            ratios[key].append(r(ok))
            out.append(f"{key} all {r(ok):.2f} lead({int(lead.sum())}) {r(lead):.2f} after {r(ok & ~lead):.2f}")
        smoothing.lead_fixed_lag = with_lead
        print(d, "k0", k0, "array from", np.flatnonzero(array_region(shot))[0], " | ".join(out), flush=True)
    o, n = np.array(ratios["old"]), np.array(ratios["new"])
    print(f"\n{o.size} draws: old RMS {np.sqrt(np.mean(o ** 2)):.3f} median {np.median(o):.3f}; new RMS "
          f"{np.sqrt(np.mean(n ** 2)):.3f} median {np.median(n):.3f}; new lower on {int(np.sum(n < o))}")


if __name__ == "__main__":
    main()
