import sys
import warnings

import numpy as np

sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parents[1]))
import ukf_draws as D
import ukf_updates as U
from bound_gap import oracle

from magfilter.campaign import array_region
from magfilter.config import load_config
from magfilter.estimators import run_method
from magfilter.preprocess import analyse_channels

warnings.simplefilter("ignore")
noise, start, seed = float(sys.argv[1]), float(sys.argv[2]), int(sys.argv[3])
methods = sys.argv[4].split(",")
cfg = load_config(overrides={"seed": {"workers": 1}})
for d, shot in D.draws(noise, start, seed, 3):
    ch = analyse_channels(shot)
    first = max(int(ch.trigger), 0)
    bnd = U.data_bounds(shot, cfg, first)
    reg = array_region(shot)
    ar = np.flatnonzero(reg)
    print(f"=== draw {d}: n {shot.n_samples} trigger {ch.trigger} array {ar[0]}-{ar[-1]} offset_kind {ch.offset_kind}")
    n = shot.n_samples
    ors = oracle(shot, shot.voltage, cfg, first, n)[1]
    for m in methods:
        try:
            tr = run_method(shot, m, {"seed": {"workers": 1}})
        except Exception as e:
            print(m, "FAILED", e)
            continue
        for k, v in tr.info.items():
            if k.startswith("auto_") or k in ("init_sample",):
                print(f"  [{m}] {k}: {str(v)[:400]}")
        b = bnd["smoother" if m == "rts" else U.BOUND_OF[m]]
        ok = reg & tr.valid & np.all(np.isfinite(tr.covariance[:, 0, :3]), axis=1) & np.all(np.isfinite(b[:, 0, :3]), axis=1)
        if not ok.any():
            print(m, "no in-array")
            continue
        idx = np.flatnonzero(ok)
        e = tr.state[idx, :3] - shot.truth[idx, :3]
        P = tr.covariance[idx, :3, :3]
        nees = np.einsum("ni,ni->n", e, np.linalg.solve(P, e[..., None])[..., 0])
        bt = np.trace(b[idx, :3, :3], axis1=1, axis2=2)
        eo = ors[idx, :3] - shot.truth[idx, :3]
        print(f"  [{m}] n {idx.size} ratio {np.sqrt((e**2).sum()/bt.sum()):.3f} oracle {np.sqrt((eo**2).sum()/bt.sum()):.3f} cov {np.mean(nees<7.815):.2f} nees {nees.mean():.2f}")
        for j in range(0, idx.size, max(1, idx.size // 12)):
            k = idx[j]
            print(f"     k {k} err {np.round(e[j]*1e3,2)} mm sd {np.round(np.sqrt(np.diag(P[j]))*1e3,2)} bnd {np.sqrt(bt[j])*1e3:.2f} nees {nees[j]:.1f} orc {np.round(eo[j]*1e3,2)}")
