"""The causal filter's cost per source model (issue 13 in the filter).

The compiled filter (``kalman.run_filter``, both updates) on the AFRL projectile
shot (ten sensors, 30 coils of 12.6 mm radius, 50 kHz, 0.1 % noise) with
each measurement model the filter can take: the point dipole over point coils
(the fast path of ``benchmarks/ukf_speed.py``), the point dipole over the
coil discs (``DISC_DIPOLE``: the real dipole kernel at the quadrature
points), and the exact cylinder and a fixed multipole over the discs
(``SOURCE``: ``physics.source_kernel``, complex step).  CPU time of the
process (``time.process_time``, best of three), per processed sample, and
the real-time factor (sample period / compute time).

Usage: python benchmarks/ukf_sources_speed.py   (prints markdown)
"""

import dataclasses
import time
import warnings

from magfilter.config import load_config
from magfilter.estimators import kalman
from magfilter.estimators.seed import initial_state
from magfilter.physics import cylinder_multipole
from magfilter.preprocess import analyse_channels
from magfilter.scenario import load_scenario, simulate

warnings.simplefilter("ignore")
RATE = 50e3


def main() -> None:
    cfg = load_config()
    shot = simulate(dataclasses.replace(load_scenario("afrl_projectile"), sample_rate=RATE), noise=0.001)
    point = dataclasses.replace(shot, coils=dataclasses.replace(shot.coils, radius=None))
    ch = analyse_channels(shot)
    init = initial_state(shot, cfg)[:3]
    q = (cfg.model.q_accel, cfg.model.q_dipole)
    print("# Filter cost per source model (`benchmarks/ukf_sources_speed.py`)\n")
    print(f"afrl_projectile, {len(shot.coils)} coils, {RATE / 1e3:g} kHz, {shot.n_samples - init[0]} samples "
          "filtered; CPU time, best of three, on a shared 2-core machine (indicative).\n")
    print("| source | coils | kernel model | points per coil | update | us per sample | real-time factor |")
    print("|---|---|---|---|---|---|---|")
    cases = [("dipole", point, None), ("dipole", shot, None), ("cylinder", shot, None),
             ("multipole", shot, list(cylinder_multipole(0.15, 0.05, 5)))]
    for src, s, shape in cases:
        c = load_config(overrides={"model": {"source": src, "shape": shape or []}})
        me = kalman.source_model(s, c, init[1][:3], init[1][3:6])[0]
        kind = "DIPOLE" if me is None else ("DISC_DIPOLE" if me.model == "dipole" else "SOURCE")
        npts = 1 if me is None else me.points.shape[1]
        for update in ("iekf", "ukf"):
            kalman.run_filter(s, *q, init, ch, update=update, source=me)      # compile / warm
            best = float("inf")
            for _ in range(3):
                t0 = time.process_time()
                kalman.run_filter(s, *q, init, ch, update=update, source=me)
                best = min(best, time.process_time() - t0)
            per = best / (s.n_samples - init[0])
            print(f"| {src} | {'disc' if s.coils.radius is not None else 'point'} | {kind} | {npts} | {update} | "
                  f"{per * 1e6:.1f} | {1.0 / (per * RATE):.2f} |", flush=True)


if __name__ == "__main__":
    main()
