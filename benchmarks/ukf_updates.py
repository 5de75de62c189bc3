"""Plain UKF against the iterated EKF (``[ukf] update``), filter and RTS
smoother, on shots drawn from the process model itself.

Each shot (:func:`make_shot`): eight-sensor box, 50 kHz, the state drawn
from the campaign's prior (``magfilter.campaign.PM_X0``, ``PM_P0``) 0.7 m
before the array's centre, then ``x_{k+1} = F x_k + w_k`` with the default
``q`` until 0.6 m past it; records start there (near) or 3.5 m out (far,
after a straight approach); white noise of ``noise`` times the largest
peak-to-peak voltage.  The estimators get the true ``q``
and the noise, but not the truth prior (they seed themselves, as on a real
record).  Scores inside the array (:func:`magfilter.campaign.score`): RMSE
over the posterior Cramér-Rao bound (filter bound for the causal filter,
smoother bound for the smoothers, :mod:`magfilter.bounds`), 95 % position
coverage, mean 12-state NEES, lost tracks (RMSE > 3x the bound), and the
shots on which the filter re-seeded itself (``auto_recoveries``).  A row's
"seeds" counts the shots with a bound and an in-array estimate; "valid in
array" is the fraction of in-array samples with an estimate (a re-seeded
causal filter has none before its new seed).

Usage: python benchmarks/ukf_updates.py [--seeds 10] [--methods ukf:ukf,ukf:iekf,rts:ukf,rts:iekf,rts:iekf:2]
(``method:update[:smoother passes]``)
"""

import argparse
import time
import warnings

import numpy as np

from magfilter.bounds import bounds
from magfilter.campaign import PM_P0, PM_X0, score
from magfilter.config import ModelConfig, load_config
from magfilter.data import MagfilterError
from magfilter.estimators import run_method
from magfilter.estimators.seed import initial_state
from magfilter.layouts import load_layout
from magfilter.preprocess import analyse_channels
from magfilter.scenario import simulate_process_model

warnings.simplefilter("ignore")
RATE = 5e4
CAUSAL = ("ukf",)


def make_shot(start: float, noise: float, seed: int, rate: float = RATE):
    """A process-model shot whose record starts ``start`` m before the array:
    the state is drawn at 0.7 m before it and follows the process model from
    there to 0.6 m past the array; a far start (3.5 m) prepends the straight,
    noise-free flight that leads to that state (a process model with
    ``q = 1e6`` would wander a metre sideways over 3 m of flight)."""
    import dataclasses

    from magfilter.models import transition
    from magfilter.physics import coil_voltages

    coils = load_layout("eight")
    x0 = PM_X0.copy()
    x0[0] = -0.7
    n = int(round(1.3 / x0[3] * rate))
    m = ModelConfig()
    shot = simulate_process_model(coils, np.arange(n) / rate, x0, PM_P0, m.q_accel, m.q_dipole, 0.0, seed)
    n_pre = int(round((start - 0.7) / x0[3] * rate))
    if n_pre > 0:
        pre = np.array([transition(-(n_pre - k) / rate) @ shot.truth[0] for k in range(n_pre)])
        truth = np.vstack([pre, shot.truth])
        volt = np.vstack([coil_voltages(pre, coils.position, coils.axis, coils.sensitivity), shot.voltage])
        shot = dataclasses.replace(shot, time=np.arange(n + n_pre) / rate, voltage=volt, truth=truth)
    sigma = noise * float(np.max(np.ptp(shot.voltage, axis=0)))
    rng = np.random.default_rng(10_000 + seed)
    shot.voltage = shot.voltage + sigma * rng.standard_normal(shot.voltage.shape)
    shot.noise_std = np.full(len(coils), sigma)
    shot.prior = None
    return shot


def run(shot, methods):
    cfg = load_config(overrides={"seed": {"workers": 1}})
    try:
        ch = analyse_channels(shot)
        k0, _, p0, _ = initial_state(shot, cfg, ch)
        filt, smooth = bounds(shot, cfg.model.q_accel, cfg.model.q_dipole, p0, k0,
                              first=min(k0, ch.trigger))
    except (MagfilterError, np.linalg.LinAlgError):
        filt = smooth = None
    rows = {}
    for label in methods:
        method, update, *passes = label.split(":")
        u = {"update": update, **({"smoother_passes": int(passes[0])} if passes else {})}
        t0 = time.perf_counter()
        try:
            tr = run_method(shot, method, {"seed": {"workers": 1}, "ukf": u})
        except Exception as err:
            rows[label] = {"failed": str(err)}
            continue
        rows[label] = score(shot, tr, filt if method in CAUSAL else smooth, time.perf_counter() - t0)
        rows[label]["recoveries"] = tr.info.get("auto_recoveries", 0)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--methods", default="ukf:ukf,ukf:iekf,rts:ukf,rts:iekf,rts:iekf:2")
    ap.add_argument("--noises", default="0.001,0.01")
    ap.add_argument("--starts", default="0.7,3.5")
    args = ap.parse_args()
    methods = args.methods.split(",")
    print(f"Process-model shots, eight-sensor box, {RATE / 1e3:g} kHz, {args.seeds} seeds per row, "
          "truth prior unknown to the estimators.\n")
    print("| noise | start (m) | method | update | seeds | valid in array | RMSE / bound (mean) | "
          "RMSE / bound (median) | pos RMSE mm | 95 % pos coverage | NEES (12) | lost (> 3x bound) | "
          "re-seeded | us/sample |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for noise in map(float, args.noises.split(",")):
        for start in map(float, args.starts.split(",")):
            res = {m: [] for m in methods}
            for seed in range(args.seeds):
                for m, r in run(make_shot(start, noise, seed), methods).items():
                    res[m].append(r)
            for m in methods:
                ok = [r for r in res[m] if "rmse_over_bound" in r]
                rb = np.array([r["rmse_over_bound"] for r in ok])

                def mean(key, rs=ok):
                    v = [r[key] for r in rs if key in r and np.isfinite(r[key])]
                    return float(np.mean(v)) if v else float("nan")

                method, update = m.split(":")[:2]
                update += f", {m.split(':')[2]} passes" if m.count(":") == 2 else ""
                valid = sum(r.get("n_valid", 0) for r in res[m]) / max(sum(r.get("n_region", 0) for r in res[m]), 1)
                print(f"| {noise:g} | {start:g} | {method} | {update} | {len(ok)}/{len(res[m])} | {valid:.2f} | "
                      f"{rb.mean():.2f} | {np.median(rb):.2f} | {mean('pos_rmse_mm'):.3f} | "
                      f"{mean('pos_cov95'):.2f} | {mean('nees'):.1f} | {int(np.sum(rb > 3.0))} | "
                      f"{sum(r.get('recoveries', 0) > 0 for r in res[m])} | {mean('us_per_sample'):.0f} |", flush=True)


if __name__ == "__main__":
    main()
