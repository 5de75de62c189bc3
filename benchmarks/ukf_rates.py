"""More data must never hurt: the same motion (the sand-target scenario)
sampled at 50 kHz, 100 kHz, 250 kHz and 1 MHz, the same per-sample noise
(0.1 % of the largest peak-to-peak voltage, given to the estimators as
``noise_std``), filtered and smoothed.

The DC offsets are set to their true value (zero) after the channel
analysis: at 1 MHz the record's pre-trigger already holds the projectile's
far field, and the offsets taken from it are biased (issue 11's fix in
``preprocess.py``); this benchmark isolates the filter from that.  Scores
inside the array: position RMSE, 95 % position coverage, mean NIS per
channel, and the Gauss-Newton evaluations per sample of the iterated update.

Usage: python benchmarks/ukf_rates.py [--updates iekf,ukf]
"""

import argparse
import dataclasses
import time
import warnings

import numpy as np

from magfilter.config import load_config
from magfilter.estimators import ukf
from magfilter.estimators.seed import initial_state
from magfilter.evaluate import array_region
from magfilter.health import channels_of
from magfilter.scenario import load_scenario, simulate

warnings.simplefilter("ignore")
RATES = (5e4, 1e5, 2.5e5, 1e6)


def scores(shot, x, p, valid):
    ok = array_region(shot) & valid
    e = x[ok, :3] - shot.truth[ok, :3]
    d2 = np.einsum("ni,ni->n", e, np.linalg.solve(p[ok, :3, :3], e[..., None])[..., 0])
    return 1e3 * float(np.sqrt(np.mean(np.sum(e ** 2, axis=1)))), float(np.mean(d2 < 7.8147)), int(ok.sum())


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--updates", default="iekf,ukf")
    ap.add_argument("--noise", type=float, default=0.001)
    args = ap.parse_args()
    base = load_scenario("sand_target")
    ref = simulate(dataclasses.replace(base, sample_rate=1e5), noise=0.0)
    sigma = args.noise * float(np.max(np.ptp(ref.voltage, axis=0)))
    print(f"sand_target, {len(ref.coils)} coils, noise {sigma:.3g} V per sample at every rate "
          f"({args.noise:g} of the 100 kHz peak-to-peak), true offsets.\n")
    print("| rate (kHz) | samples | update | method | in-array samples | pos RMSE mm | 95 % pos coverage "
          "| mean NIS per channel | evaluations per sample | s |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for rate in RATES:
        shot = simulate(dataclasses.replace(base, sample_rate=rate), noise=0.0)
        rng = np.random.default_rng(int(rate))
        shot.voltage = shot.voltage + sigma * rng.standard_normal(shot.voltage.shape)
        shot.noise_std = np.full(len(shot.coils), sigma)
        for update in args.updates.split(","):
            cfg = load_config(overrides={"ukf": {"update": update}})
            t0 = time.process_time()
            ch = channels_of(shot, cfg)
            ch.offset[:] = 0.0
            init = initial_state(shot, cfg, ch)[:3]
            q = (cfg.model.q_accel, cfg.model.q_dipole)
            run = ukf.run_filter(shot, *q, init, ch, **ukf.filter_options(cfg))
            t_f = time.process_time() - t0
            xs, ps = ukf.rts_smooth(run, shot.time, *q)
            t_s = time.process_time() - t0
            nis = float(np.nansum(run.nis) / max(np.sum(run.n_used), 1))
            ev = float(np.mean(run.iterations[run.processed]))
            # the track's rts: backward extension, then Gauss-Newton over the whole trajectory
            xb, pb, back, _ = ukf.extend_backward(shot, ch, xs, ps, run.k0, *q, cfg, None)
            first = int(np.argmax(run.processed | back))
            xg, pg, again = ukf.trajectory_smooth(shot, ch, xb, first, *q, cfg, None,
                                                  int(cfg.ukf.smoother_passes) - 1, pb)
            t_g = time.process_time() - t0
            for method, x, p, sec, ok in (("filter", run.x, run.p, t_f, run.processed),
                                          ("rts", xs, ps, t_s, run.processed),
                                          ("rts, iterated", xg, pg, t_g,
                                           run.processed if again is None else again.processed)):
                rmse, cov, n = scores(shot, x, p, ok)
                print(f"| {rate / 1e3:g} | {shot.n_samples} | {update} | {method} | {n} | {rmse:.3f} | {cov:.2f} | "
                      f"{nis:.2f} | {ev:.2f} | {sec:.1f} |", flush=True)


if __name__ == "__main__":
    main()
