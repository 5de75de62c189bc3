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
over the data-only posterior Cramér-Rao bound (:func:`data_bounds`: a
diffuse prior at the trigger; the filter bound for the causal filter, the
smoother bound for rts and graph, the fixed-lag bound for fixedlag), a
second ratio (the causal filter against the bound from its own seed, the
fixed-lag smoother against the smoothing bound), the ratio to the same
bound with every coil's DC offset an unknown known beforehand only to its
pre-trigger's std (:func:`pretrigger_bounds`: no estimator knows the
offsets better; RMS over the shots with pre-trigger offsets), 95 % position coverage,
mean 12-state NEES, lost tracks (RMSE > 3x the bound), and the shots on
which the filter re-seeded itself (``auto_recoveries``).  A row's "seeds"
counts the shots with a bound and an in-array estimate; "valid in array" is
the fraction of in-array samples with an estimate.  A last table checks the
whole-record pointwise seed against the truth (:func:`seed_check`).

Usage: python benchmarks/ukf_updates.py [--seeds 10] [--first-seed 0]
[--methods ukf,rts:iekf:1,rts,graph,fixedlag] [--noises 0.001,0.01]
[--starts 0.7,3.5] [--jsonl FILE]
(``method[:update[:smoother passes]]``)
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


def _lag(shot, cfg) -> int:
    return int(round(float(cfg.graph.lag) / float(np.median(np.diff(shot.time)))))


def data_bounds(shot, cfg, first):
    """Data-only bounds from ``first`` (a diffuse prior there: the estimators
    know no prior): filter, smoother and fixed-lag (``[graph] lag``)."""
    from magfilter.bounds import DIFFUSE, filter_bound, fixed_lag_bound, shot_information, smoother_bound

    f, q, jz, s = shot_information(shot, cfg.model.q_accel, cfg.model.q_dipole)
    ss = np.outer(s, s)
    lag = _lag(shot, cfg)
    out = {}
    for key, fn in (("filter", filter_bound), ("smoother", smoother_bound),
                    ("fixedlag", lambda *a: fixed_lag_bound(*a, lag))):
        b = np.full((shot.n_samples, 12, 12), np.nan)
        b[first:] = fn(f[first:], q[first:], jz[first:], DIFFUSE * np.eye(12)) * ss
        out[key] = b
    return out


def pretrigger_bounds(shot, cfg, ch, first):
    """The same bounds with every coil's DC offset an unknown known beforehand
    to the pre-trigger's std (:func:`magfilter.bounds.offset_bounds`), or None
    where the analysed channels have no pre-trigger offsets."""
    from magfilter.bounds import offset_bounds

    std = np.asarray(ch.offset_std, float) if ch.offset_std is not None else None
    if not (ch.offsets_measured and ch.offset_kind == "pretrigger" and std is not None and np.all(std > 0)):
        return None
    return offset_bounds(shot, cfg.model.q_accel, cfg.model.q_dipole, std, first, _lag(shot, cfg))


BOUND_OF = {"ukf": "filter", "rts": "smoother", "graph": "smoother", "fixedlag": "fixedlag"}
"""Each method's own bound; the second ratio column is the causal filter's
against the bound from its own seed and the fixed-lag smoother's against the
smoothing bound."""


def _nees(x0, p0, truth):
    from scipy.stats import chi2

    e = x0 - truth
    d12 = float(e @ np.linalg.solve(p0, e))
    d3 = float(e[:3] @ np.linalg.solve(p0[:3, :3], e[:3]))
    return d12, bool(d12 < chi2.ppf(0.95, 12)), bool(d3 < chi2.ppf(0.95, 3))


def seed_check(shot, cfg, ch, filt=None):
    """The filters' start (:func:`magfilter.estimators.trajectory.start_state`: the
    batch start, else the pointwise seed) and the pointwise seed alone
    (``pw_``), each against the truth at its sample: 12-state and position
    NEES, the start sample, and the first sample where the data-only filter
    bound ``filt`` says the position is determined (std below ``[seed]
    start_position_std``, the batch start's acceptance)."""
    from magfilter.estimators.trajectory import start_state

    k0, x0, p0, info, _ = start_state(shot, ch, cfg)
    d12, in12, in3 = _nees(x0, p0, shot.truth[k0])
    out = {"seed_sample": k0, "seed_frac": k0 / shot.n_samples, "seed_nees": d12, "seed_in12": in12,
           "seed_in3": in3, "seed_source": info.get("init_source", "")}
    if filt is not None:
        std = np.sqrt(np.nanmax(np.einsum("nii->ni", filt[:, :3, :3]), axis=1))
        det = np.flatnonzero(std < cfg.seed.start_position_std)
        out["determined_at"] = int(det[0]) if det.size else -1
    try:
        kp, xp, pp, _ = initial_state(shot, cfg, ch)
        d12, in12, in3 = _nees(xp, pp, shot.truth[kp])
        out.update(pw_sample=kp, pw_nees=d12, pw_in12=in12, pw_in3=in3)
    except MagfilterError:
        pass
    return k0, p0, out


def run(shot, methods):
    cfg = load_config(overrides={"seed": {"workers": 1}})
    ch = analyse_channels(shot)
    first = max(int(ch.trigger), 0)
    data = data_bounds(shot, cfg, first)
    pre = pretrigger_bounds(shot, cfg, ch, first)
    try:
        k0, p0, seed = seed_check(shot, cfg, ch, data["filter"])
        own = bounds(shot, cfg.model.q_accel, cfg.model.q_dipole, p0, k0)[0]
    except (MagfilterError, np.linalg.LinAlgError):
        seed, own = {}, None
    rows = {}
    for label in methods:
        method, update, *passes = (label.split(":") + ["iekf"])[:2] + label.split(":")[2:]
        u = {"update": update, **({"smoother_passes": int(passes[0])} if passes else {})}
        t0 = time.perf_counter()
        try:
            tr = run_method(shot, method, {"seed": {"workers": 1}, "ukf": u})
        except Exception as err:
            rows[label] = {"failed": str(err)}
            continue
        dt = time.perf_counter() - t0
        rows[label] = score(shot, tr, data[BOUND_OF[method]], dt)
        second = own if method == "ukf" else data["smoother"] if method == "fixedlag" else None
        if second is not None:
            r2 = score(shot, tr, second, dt).get("rmse_over_bound")
            if r2 is not None:
                rows[label]["ratio2"] = r2
        if pre is not None:
            r3 = score(shot, tr, pre[BOUND_OF[method]], dt).get("rmse_over_bound")
            if r3 is not None:
                rows[label]["ratio_offsets"] = r3
        rows[label]["recoveries"] = tr.info.get("auto_recoveries", 0)
        rows[label]["start_source"] = tr.info.get("init_source", "")
        rows[label]["events"] = len(getattr(tr, "events", {}) or {})
    return rows, seed


def seed_row(noise, start, seeds):
    """One row of the start table: the filters' start and the pointwise seed."""
    sv = [s for s in seeds if s]
    pw = [s for s in seeds if "pw_sample" in s]

    def med(key, rs):
        v = [r[key] for r in rs if key in r]
        return float(np.median(v)) if v else float("nan")

    def avg(key, rs):
        v = [r[key] for r in rs if key in r]
        return float(np.mean(v)) if v else float("nan")

    late = [s["seed_sample"] - s["determined_at"] for s in sv if s.get("determined_at", -1) >= 0]
    batch = sum(s.get("seed_source") == "batch" for s in sv)
    return (f"| {noise:g} | {start:g} | {len(sv)}/{len(seeds)} ({batch} batch) | {med('seed_sample', sv):.0f} | "
            f"{med('determined_at', sv):.0f} | {np.median(late) if late else float('nan'):.0f} | "
            f"{avg('seed_in3', sv):.2f} | {avg('seed_in12', sv):.2f} | {med('seed_nees', sv):.1f} | "
            f"{len(pw)}/{len(seeds)} | {med('pw_sample', pw):.0f} | {avg('pw_in3', pw):.2f} | "
            f"{med('pw_nees', pw):.1f} |")


SEED_HEADER = ("| noise | start (m) | started | start sample (median) | determined at (median) | "
               "start - determined (median) | 95 % position coverage | 95 % 12-state coverage | NEES (12, median) | "
               "pointwise seeded | pointwise sample (median) | pointwise 95 % position coverage | "
               "pointwise NEES (12, median) |\n|---|---|---|---|---|---|---|---|---|---|---|---|---|")


def _label(m):
    parts = m.split(":")
    upd = parts[1] if len(parts) > 1 else "iekf"
    return parts[0], upd + (f", {parts[2]} passes" if len(parts) > 2 else "")


def table(res, noise, start, methods):
    """Rows of one (noise, start) cell: per-shot results ``res[method]``."""
    lines = []
    for m in methods:
        ok = [r for r in res[m] if "rmse_over_bound" in r]
        rb = np.array([r["rmse_over_bound"] for r in ok]) if ok else np.array([np.nan])

        def mean(key, rs=ok):
            v = [r[key] for r in rs if key in r and np.isfinite(r[key])]
            return float(np.mean(v)) if v else float("nan")

        method, update = _label(m)
        valid = sum(r.get("n_valid", 0) for r in res[m]) / max(sum(r.get("n_region", 0) for r in res[m]), 1)
        r2 = mean("ratio2")
        ro = np.array([r["ratio_offsets"] for r in ok if "ratio_offsets" in r])
        rms_off = f"{np.sqrt(np.mean(ro ** 2)):.2f} ({len(ro)})" if ro.size else ""
        lines.append(f"| {noise:g} | {start:g} | {method} | {update} | {len(ok)}/{len(res[m])} | {valid:.2f} | "
                     f"{rb.mean():.2f} | {np.median(rb):.2f} | {np.sqrt(np.mean(rb ** 2)):.2f} | "
                     f"{'' if np.isnan(r2) else f'{r2:.2f}'} | {rms_off} | {mean('pos_rmse_mm'):.3f} | "
                     f"{mean('pos_cov95'):.2f} | {mean('nees'):.1f} | {int(np.sum(rb > 3.0))} | "
                     f"{sum(r.get('recoveries', 0) > 0 for r in res[m])} | {mean('us_per_sample'):.0f} |")
    return lines


HEADER = ("| noise | start (m) | method | update | seeds | valid in array | RMSE / bound (mean) | "
          "RMSE / bound (median) | RMSE / bound (RMS) | second ratio | RMSE / bound, offsets unknown (RMS, shots) | "
          "pos RMSE mm | 95 % pos coverage | NEES (12) | lost (> 3x bound) | re-seeded | us/sample |\n"
          "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")


def main() -> None:
    import json

    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--methods", default="ukf,rts:iekf:1,rts,graph,fixedlag")
    ap.add_argument("--noises", default="0.001,0.01")
    ap.add_argument("--starts", default="0.7,3.5")
    ap.add_argument("--jsonl", default=None, help="also write every shot's scores here, one JSON line each")
    args = ap.parse_args()
    methods = args.methods.split(",")
    sink = open(args.jsonl, "a") if args.jsonl else None
    print(f"Process-model shots, eight-sensor box, {RATE / 1e3:g} kHz, {args.seeds} seeds per row, "
          "truth prior unknown to the estimators.\n")
    tables, seeds_rows = [], []
    for noise in map(float, args.noises.split(",")):
        for start in map(float, args.starts.split(",")):
            res = {m: [] for m in methods}
            seeds = []
            for seed in range(args.first_seed, args.first_seed + args.seeds):
                rows, sd = run(make_shot(start, noise, seed), methods)
                seeds.append(sd)
                for m, r in rows.items():
                    res[m].append(r)
                if sink:
                    sink.write(json.dumps({"noise": noise, "start": start, "seed": seed, "seed_check": sd,
                                           "rows": rows}, default=float) + "\n")
                    sink.flush()
            lines = table(res, noise, start, methods)
            tables += lines
            print(HEADER)
            print("\n".join(lines), flush=True)
            seeds_rows.append(seed_row(noise, start, seeds))
    print("\nAll rows:\n")
    print(HEADER)
    print("\n".join(tables))
    print("\nThe filters' start (batch start, else the pointwise seed) and the pointwise seed alone, against "
          "the truth at their samples:\n")
    print(SEED_HEADER)
    print("\n".join(seeds_rows))


if __name__ == "__main__":
    main()
