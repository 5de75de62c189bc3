"""Per draw: the causal Tracker's batch-start attempts and why each was refused; the whole-record scan's start."""
import sys
import warnings

import numpy as np
from scipy.stats import chi2

sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parents[1]))
import ukf_draws as D

from magfilter.campaign import array_region
from magfilter.config import load_config
from magfilter.estimators import trajectory as T
from magfilter.estimators import ukf as U
from magfilter.estimators.offsets import shot_channels

warnings.simplefilter("ignore")
LOG = []
orig_solve = T.BatchStart._solve_at
orig_attempt = T.BatchStart.attempt
orig_ffr = T.BatchStart._far_field_refit


def solve_at(self, shot, ch, end, lo, offsets=False, **kw):
    COST.clear()
    got = orig_solve(self, shot, ch, end, lo, offsets, **kw)
    pairs = [(COST[i], COST[i + 1][1]) for i in range(len(COST) - 1) if not isinstance(COST[i], tuple)
             and isinstance(COST[i + 1], tuple)]
    tr = self.trajectory
    rec = {"end": end, "lo": lo, "off": offsets, "ok": got is not None, "trig": int(ch.trigger),
           "npre": int(ch.n_pretrigger), "kind": ch.offset_kind,
           "costs": " ".join(f"{c:.0f}/{d}({chi2.ppf(0.999, d):.0f})" for c, d in pairs)}
    if got is not None:
        rec["std"] = got[1]["init_position_std_m"]
        rec["chi2"] = got[1]["init_chi2"]
    elif tr is not None and tr[2] == end:
        rec["why"] = "consistent but std/box"
    else:
        rec["why"] = "inconsistent (chi2)"
    LOG.append(rec)
    return got


def ffr(self, shot, ch, end, lo, got):
    out = orig_ffr(self, shot, ch, end, lo, got)
    LOG.append({"ffr": True, "end": end, "in_ok": got is not None, "out_ok": out is not None})
    return out


COST = []
orig_cost = T.trajectory_cost


def cost_log(*a, **k):
    c = orig_cost(*a, **k)
    COST.append(c)
    return c


class _Chi2:
    def ppf(self, q, dof):
        COST.append(("dof", dof))
        return chi2.ppf(q, dof)


T.trajectory_cost = cost_log
T.chi2 = _Chi2()
T.BatchStart._solve_at = solve_at
T.BatchStart._far_field_refit = ffr


def main():
    cells = [(int(a.split("d")[0]), int(a.split("d")[1])) for a in sys.argv[1].split(",")]
    extra = {} if len(sys.argv) < 3 else __import__("json").loads(sys.argv[2])
    cfg = load_config(overrides={"seed": {"workers": 1}, **extra})
    for seed, d in cells:
        shot = dict(D.draws(0.01, 0.7, seed, d + 1))[d]
        reg = np.flatnonzero(array_region(shot))
        LOG.clear()
        try:
            run, tr = U.causal_run(shot, cfg)
            k0 = tr.init[0]
            said = tr.start_info.get("auto_init", "")[:200]
            sd = tr.start_info.get("init_position_std_m")
        except Exception as e:
            k0, said, sd = None, str(e)[:120], None
        causal = list(LOG)
        LOG.clear()
        ch = shot_channels(shot, cfg)[0]
        got = T.scan_start(shot, ch, cfg)
        for r in LOG:
            if not r.get("ffr") and r["ok"]:
                print(f"   whole: end {r['end']} lo {r['lo']} kind {r['kind']} std {r['std']:.4g} chi2 {r['chi2']:.3g} costs {r['costs']}")
        whole = None if got is None else (got[0][0], got[1]["init_position_std_m"])
        print(f"== seed {seed} d{d}: n {shot.n_samples} array {reg[0]}-{reg[-1]} whole trig {ch.trigger} "
              f"npre {ch.n_pretrigger}; causal start {k0} std {sd} | whole-record start {whole}")
        print("   causal said:", said)
        for r in causal:
            if r.get("ffr"):
                print(f"   far-refit at {r['end']}: in {r['in_ok']} out {r['out_ok']}")
                continue
            print(f"   end {r['end']} lo {r['lo']} trig {r['trig']} npre {r['npre']} kind {r['kind']} off {r['off']} "
                  f"ok {r['ok']} {r.get('why', '')} std {r.get('std', float('nan')):.4g} chi2 {r.get('chi2', float('nan')):.3g} costs {r['costs']}")


main()
