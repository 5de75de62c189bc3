"""More data must never hurt: the same motion (the sand-target scenario)
sampled at 50 kHz, 100 kHz, 250 kHz and 1 MHz, with the same per-sample
noise (0.1 % of the 100 kHz record's largest peak-to-peak voltage).

Two modes:

- ``--mode default`` (the default): every method as a user runs it
  (:func:`magfilter.estimators.run_method` with the default configuration);
  the shot carries no ``noise_std``, so offsets and noise are decided from
  the data (the pre-trigger window, or the whole record), as they are on a
  recorded shot.  Figures inside the array: position RMSE, 95 % position
  coverage, the valid fraction, and what the channel analysis decided
  (pre-trigger samples used, the offsets' source).
- ``--mode true-offsets`` (sessions 3 and 4): the filter and RTS smoother
  alone, with ``noise_std`` given and the DC offsets set to their true
  value (zero) after the channel analysis, which isolates the filter from
  the channel analysis.

Usage: python benchmarks/ukf_rates.py [--mode default] [--methods ukf,rts,fixedlag,graph]
       [--rates 50,100,250,1000] [--updates iekf,ukf]
"""

import argparse
import dataclasses
import time
import warnings

import numpy as np
from provenance import commit as provenance_commit

from magfilter.config import load_config
from magfilter.estimators import kalman, run_method, smoothing, trajectory
from magfilter.estimators.seed import initial_state
from magfilter.evaluate import array_region, track_errors
from magfilter.health import channels_of
from magfilter.preprocess import analyse_channels
from magfilter.scenario import load_scenario, simulate

warnings.simplefilter("ignore")
RATES = (5e4, 1e5, 2.5e5, 1e6)


def rate_shot(rate: float, noise: float = 0.001, scenario: str = "sand_target", with_noise_std: bool = False):
    """The scenario's motion sampled at ``rate`` (Hz), with white noise of
    ``noise`` times the 100 kHz record's largest peak-to-peak voltage (the
    same per-sample noise at every rate: the seed is the rate), and no
    ``noise_std`` unless ``with_noise_std``."""
    base = load_scenario(scenario)
    ref = simulate(dataclasses.replace(base, sample_rate=1e5), noise=0.0)
    sigma = noise * float(np.max(np.ptp(ref.voltage, axis=0)))
    shot = simulate(dataclasses.replace(base, sample_rate=rate), noise=0.0)
    rng = np.random.default_rng(int(rate))
    shot.voltage = shot.voltage + sigma * rng.standard_normal(shot.voltage.shape)
    shot.noise_std = np.full(len(shot.coils), sigma) if with_noise_std else None
    return shot, sigma


def scores(shot, x, p, valid):
    ok = array_region(shot) & valid
    e = x[ok, :3] - shot.truth[ok, :3]
    d2 = np.einsum("ni,ni->n", e, np.linalg.solve(p[ok, :3, :3], e[..., None])[..., 0])
    return 1e3 * float(np.sqrt(np.mean(np.sum(e ** 2, axis=1)))), float(np.mean(d2 < 7.8147)), int(ok.sum())


def default_mode(args) -> None:
    import os

    print(f"commit {provenance_commit()}, load average {os.getloadavg()[0]:.1f} at the start "
          "('CPU s' is CPU time per shot, indicative under load)\n")
    print("| rate (kHz) | samples | method | in-array samples | valid in array | pos RMSE mm | 95 % pos coverage "
          "| pre-trigger samples used | offsets | noise | CPU s |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for rate in [float(r) * 1e3 for r in args.rates.split(",")]:
        shot, sigma = rate_shot(rate, args.noise)
        ch = analyse_channels(shot)
        for method in args.methods.split(","):
            t0 = time.process_time()
            try:
                tr = run_method(shot, method, {"seed": {"workers": 1}})
                e = track_errors(shot, tr)
                rmse, cov = e.get("pos_rmse_mm", np.nan), e.get("pos_coverage95", np.nan)
                valid = e["n_valid"] / max(e["n_region"], 1)
                n_reg = e["n_region"]
            except Exception as ex:          # a failure is a row of the table, said
                rmse = cov = valid = np.nan
                n_reg = int(array_region(shot).sum())
                print(f"<!-- {method} at {rate / 1e3:g} kHz failed: {type(ex).__name__}: {ex} -->")
            print(f"| {rate / 1e3:g} | {shot.n_samples} | {method} | {n_reg} | {valid:.2f} | {rmse:.3f} | "
                  f"{cov:.2f} | {ch.n_pretrigger} | {ch.offset_source} | {ch.noise_source} | "
                  f"{time.process_time() - t0:.1f} |", flush=True)


def true_offsets_mode(args) -> None:
    print(f"sand_target, noise {args.noise:g} of the 100 kHz peak-to-peak per sample at every rate, true offsets.\n")
    print("| rate (kHz) | samples | update | method | in-array samples | pos RMSE mm | 95 % pos coverage "
          "| mean NIS per channel | evaluations per sample | s |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for rate in [float(r) * 1e3 for r in args.rates.split(",")]:
        shot, _ = rate_shot(rate, args.noise, with_noise_std=True)
        for update in args.updates.split(","):
            cfg = load_config(overrides={"ukf": {"update": update}})
            t0 = time.process_time()
            ch = channels_of(shot, cfg)
            ch.offset[:] = 0.0
            init = initial_state(shot, cfg, ch)[:3]
            q = (cfg.model.q_accel, cfg.model.q_dipole)
            run = kalman.run_filter(shot, *q, init, ch, **kalman.filter_options(cfg))
            t_f = time.process_time() - t0
            xs, ps = smoothing.rts_smooth(run, shot.time, *q)
            t_s = time.process_time() - t0
            nis = float(np.nansum(run.nis) / max(np.sum(run.n_used), 1))
            ev = float(np.mean(run.iterations[run.processed]))
            # the track's rts: backward extension, then Gauss-Newton over the whole trajectory
            xb, pb, back, _ = trajectory.extend_backward(shot, ch, xs, ps, run.k0, *q, cfg, None)
            first = int(np.argmax(run.processed | back))
            xg, pg, again = trajectory.trajectory_smooth(shot, ch, xb, first, *q, cfg, None,
                                                         int(cfg.ukf.smoother_passes) - 1, pb)
            t_g = time.process_time() - t0
            for method, x, p, sec, ok in (("filter", run.x, run.p, t_f, run.processed),
                                          ("rts", xs, ps, t_s, run.processed),
                                          ("rts, iterated", xg, pg, t_g,
                                           run.processed if again is None else again.processed)):
                rmse, cov, n = scores(shot, x, p, ok)
                print(f"| {rate / 1e3:g} | {shot.n_samples} | {update} | {method} | {n} | {rmse:.3f} | {cov:.2f} | "
                      f"{nis:.2f} | {ev:.2f} | {sec:.1f} |", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--mode", default="default", choices=("default", "true-offsets"))
    ap.add_argument("--methods", default="ukf,rts,fixedlag,graph")
    ap.add_argument("--rates", default="50,100,250,1000", help="kHz")
    ap.add_argument("--updates", default="iekf,ukf", help="true-offsets mode only")
    ap.add_argument("--noise", type=float, default=0.001)
    args = ap.parse_args()
    (default_mode if args.mode == "default" else true_offsets_mode)(args)


if __name__ == "__main__":
    main()
