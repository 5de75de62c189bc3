"""Finite magnets and finite coils (issue 13): the source models of
:mod:`magfilter.physics` on shots simulated with the exact cylinder field
averaged over 12.6 mm-radius coil discs.

1. The multipole's truncation error against the exact cylinder, with distance.
2. Tracking: the AFRL projectile (50 mm diameter, 150 mm and 200 mm long,
   uniform; a nosed 100 mm body made of two coaxial cylinders of different
   strength) through the sand target, ten and eight sensors, noise 0, 0.1 %
   and 1 %; each beside the same motion with a point dipole (and the same
   coils).  Methods: ``rts`` and ``ukf`` (the causal filter) with
   ``[model] source`` = dipole and cylinder (size given), both over the
   shot's coil discs, rts also with ``multipole`` (size unknown: its
   smoother estimates the shape) and ``auto`` on the shot without its size
   (its score test chooses), and the ``graph`` with ``[model] source`` =
   dipole, multipole (shape unknown, estimated), cylinder (size given: the
   nosed body is given its overall 100 x 50 mm, uniform assumed), ``auto``
   on the shot with its size (``sized``: the given-size check decides) and
   ``auto`` on the shot without its size (the score test at the dipole's
   solution chooses dipole or multipole).
   The nosed shot's error is against its magnetic centre (10 mm ahead of the
   reference point): the magnetisation alone cannot say where the geometric
   centre is.
3. Speed of the measurement kernels (voltages + Jacobian, 25 states x 30 coils).

Usage: python benchmarks/finite_magnet.py [--quick] [--methods rts,ukf,graph] [--shots a,b] [--noises 0.001,0]
[--drag auto|none|poncelet] (the graph's ``[graph] drag_model``; default: its default, ``auto``)
[--q-dipole Q] (``[model] q_dipole`` for every method; default: the configuration's)
[--sources point:dipole,finite:multipole,finite:cylinder,finite:sized] (only these runs: ``point:`` or ``finite:`` and a
source, or a bare source for both; default: all)
[--seeds 3,5,7] (the noise draws: each shot is simulated at each seed; default: the scenario's own seed)
(prints markdown)
"""

import dataclasses
import sys
import time
import warnings

import numpy as np

from magfilter import physics as ph
from magfilter.estimators import run_method
from magfilter.estimators.graph import SHAPE_ORDERS
from magfilter.evaluate import track_errors
from magfilter.scenario import load_scenario, simulate

warnings.simplefilter("ignore")

SHOTS = [("afrl_projectile", "ten sensors, 50 x 150 mm uniform"),
         ("afrl_projectile_long8", "eight sensors, 50 x 200 mm uniform"),
         ("afrl_nosed", "ten sensors, nosed 50 x 100 mm, two cylinders"),
         ("small_magnet", "eight sensors, 15 x 26 mm uniform, straight pass (noise-free only)")]
NOISES = [0.001, 0.01, 0.0]
NOISE_FREE = ("afrl_projectile", "small_magnet")
"""The shots also run noise-free (small_magnet only noise-free: its scenario is)."""


def truncation_table() -> list[str]:
    rng = np.random.default_rng(0)
    dirs = rng.normal(size=(400, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    m = np.array([0.0, 0.0, 2.0])
    out = ["| body | r (m) | r / L | dipole (l=1) | l <= 3 | l <= 5 | l <= 7 |", "|---|---|---|---|---|---|---|"]
    for length in (0.15, 0.2):
        for r in (0.15, 0.2, 0.25, 0.3, 0.35, 0.5, 1.0):
            ex = ph.source_field(dirs * r, np.zeros(3), m, "cylinder", (length, 0.05))
            cells = []
            for order in (1, 3, 5, 7):
                c = ph.cylinder_multipole(length, 0.05, order)
                b = ph.source_field(dirs * r, np.zeros(3), m, "multipole", c) if order > 1 else \
                    ph.source_field(dirs * r, np.zeros(3), m)
                cells.append(f"{np.max(np.linalg.norm(b - ex, axis=1) / np.linalg.norm(ex, axis=1)):.1e}")
            out.append(f"| 50 x {length * 1e3:.0f} mm | {r:.2f} | {r / length:.1f} | " + " | ".join(cells) + " |")
    return out


def magnetic_centre_truth(shot, sc):
    """The truth moved to the body's magnetic centre (the magnetisation's
    centroid along the axis), where the multipole's c_2 vanishes."""
    zc = float(np.sum(sc.magnet[:, 2] * sc.magnet[:, 3])) if sc.magnet is not None else 0.0
    if zc == 0.0:
        return shot.truth, 0.0
    t = shot.truth.copy()
    mabs = np.linalg.norm(t[:, 6:9], axis=1, keepdims=True)
    t[:, :3] += zc * t[:, 6:9] / mabs * sc.nose_sign
    t[:, 3:6] += zc * t[:, 9:12] / mabs * sc.nose_sign
    return t, zc


def tracking_rows(quick: bool, methods: list[str]) -> tuple[list[str], list[str], list[str], list[str], list[str]]:
    rows = ["| shot | noise | magnet | method | source | pos RMSE (mm) | 95 % coverage | seconds | CPU seconds |",
            "|---|---|---|---|---|---|---|---|---|"]
    shape_rows = ["| shot | noise | method, source | "
                  + " | ".join(f"c{o} (mm^{o - 1})" + (" est +- std / truth" if i == 0 else "")
                               for i, o in enumerate(SHAPE_ORDERS))
                  + " | lever d (mm) est +- std / truth | drag c2 (1/m) |",
                  "|---|---|---|" + "---|" * (len(SHAPE_ORDERS) + 2)]
    score_rows = ["| shot | noise | magnet | score statistic | threshold (chi^2 on the estimated orders, 0.999) "
                  "| auto chooses |",
                  "|---|---|---|---|---|---|"]
    q_rows = ["| shot | noise | magnet | source | the graph's q_dipole (`auto_q_dipole`) |", "|---|---|---|---|---|"]
    check_rows = ["| shot | noise | source | likelihood ratio | threshold | `auto_source_check` |", "|---|---|---|---|---|---|"]
    shots = SHOTS[:1] if quick else SHOTS
    noises = [0.001] if quick else NOISES
    if "--shots" in sys.argv:
        want = sys.argv[sys.argv.index("--shots") + 1].split(",")
        shots = [s for s in SHOTS if s[0] in want]
    if "--noises" in sys.argv:
        noises = [float(x) for x in sys.argv[sys.argv.index("--noises") + 1].split(",")]
    seeds = [None]
    if "--seeds" in sys.argv:
        seeds = [int(x) for x in sys.argv[sys.argv.index("--seeds") + 1].split(",")]
    for name, desc, noise, seed in [(a, b, c, d) for a, b in shots for c in noises for d in seeds]:
        sc = load_scenario(name)
        tag = name if seed is None else f"{name} (seed {seed})"
        if (noise != 0.0 and name == "small_magnet") or (noise == 0.0 and name not in NOISE_FREE):
            continue        # noise-free: the shots of NOISE_FREE show it (see the text)
        for finite in (False, True):
            s = sc if finite else dataclasses.replace(sc, magnet=None, magnet_uniform=False)
            shot = simulate(s, noise=noise, seed=seed)
            truth, zc = magnetic_centre_truth(shot, s)
            if finite and s.magnet is not None and not s.magnet_uniform:
                # the nosed body: its overall size, as a user would measure it
                span = np.r_[s.magnet[:, 2] - s.magnet[:, 0] / 2, s.magnet[:, 2] + s.magnet[:, 0] / 2]
                shot.attrs.update(magnet_length=float(span.max() - span.min()),
                                  magnet_diameter=float(s.magnet[:, 1].max()))
            ev = dataclasses.replace(shot, truth=truth)
            runs = []
            for method in ("rts", "ukf"):
                if method in methods:
                    runs += [(method, "dipole")] + ([(method, "cylinder")] if finite else [])
            if "rts" in methods:
                # the size unknown: rts's smoother estimates the multipole's shape (multipole), or
                # its score test decides (auto, on the shot without its size)
                runs += ([("rts", "multipole")] if finite else []) + [("rts", "auto")]
            if "graph" in methods:
                runs += [("graph", "dipole")]
                if finite:
                    # sized: auto on the shot with its size (the given-size check decides)
                    runs += [("graph", "multipole"), ("graph", "cylinder"), ("graph", "sized")]
                runs += [("graph", "auto")]
            if "--sources" in sys.argv:
                want = sys.argv[sys.argv.index("--sources") + 1].split(",")
                kind = "finite" if finite else "point"
                runs = [r for r in runs if r[1] in want or f"{kind}:{r[1]}" in want]
            unsized = dataclasses.replace(shot, attrs={k: v for k, v in shot.attrs.items() if "magnet" not in k})
            tracks = {}
            for method, src in runs:
                t0, c0 = time.perf_counter(), time.process_time()
                try:
                    cfg = {"model": {"source": "auto" if src == "sized" else src}}
                    if "--q-dipole" in sys.argv:
                        cfg["model"]["q_dipole"] = float(sys.argv[sys.argv.index("--q-dipole") + 1])
                    if method == "graph" and "--drag" in sys.argv:
                        cfg["graph"] = {"drag_model": sys.argv[sys.argv.index("--drag") + 1]}
                    tr = run_method(unsized if src == "auto" else shot, method, cfg)
                except Exception as exc:       # a failure is a result: say so in the table
                    rows.append(f"| {tag} | {noise:g} | {'finite' if finite else 'point dipole'} | {method} | "
                                f"{src or 'dipole'} | failed: {type(exc).__name__}: {' '.join(str(exc).split())[:60]} | | |")
                    print(rows[-1], file=sys.stderr, flush=True)
                    continue
                sec, cpu = time.perf_counter() - t0, time.process_time() - c0
                tracks[method, src] = tr
                e = track_errors(ev, tr)
                label = src or "dipole"
                if src == "auto":
                    label = f"auto (size not given): {tr.info.get('auto_source_model')}"
                if src == "sized":
                    label = f"auto (size given): {tr.info.get('source_model')}"
                if method == "graph" and "auto_source_check" in tr.info:
                    check_rows.append(f"| {tag} | {noise:g} | {label} | {tr.info['auto_source_check_lr']:.4g} | "
                                      f"{tr.info['auto_source_check_threshold']:.3g} | {tr.info['auto_source_check']} |")
                    print(check_rows[-1], file=sys.stderr, flush=True)
                rows.append(f"| {tag} | {noise:g} | {'finite' if finite else 'point dipole'} | {method} | "
                            f"{label} | {e.get('pos_rmse_mm', float('nan')):.3f} | "
                            f"{e.get('pos_coverage95', float('nan')):.2f} | {sec:.1f} | {cpu:.1f} |")
                print(rows[-1], file=sys.stderr, flush=True)
                if method == "rts" and "shape_c3" in tr.info:
                    true_c = ph.cylinders_multipole(s.magnet, int(SHAPE_ORDERS.max()), zc) if s.magnet is not None else np.zeros(int(SHAPE_ORDERS.max()) - 1)
                    cells = []
                    for order in SHAPE_ORDERS:             # rts estimates physics.SHAPE_ORDERS only
                        if order not in ph.SHAPE_ORDERS:
                            cells.append("-")
                            continue
                        unit = 1e3 ** (order - 1)          # m^(l-1) -> mm^(l-1)
                        cells.append(f"{tr.info[f'shape_c{order}'] * unit:.4g} +- "
                                     f"{tr.info[f'shape_c{order}_std'] * unit:.2g} / "
                                     f"{true_c[order - 2] * unit:.4g}")
                    shape_rows.append(f"| {tag} | {noise:g} | rts {label} | " + " | ".join(cells) + " | - | - |")
                    print(shape_rows[-1], file=sys.stderr, flush=True)
                if method == "graph" and "auto_q_dipole" in tr.info:
                    q_rows.append(f"| {tag} | {noise:g} | {'finite' if finite else 'point dipole'} | "
                                  f"{label} | {' '.join(str(tr.info['auto_q_dipole']).split())} |")
                    print(q_rows[-1], file=sys.stderr, flush=True)
                if method == "rts" and src == "auto" and "auto_source_score" in tr.info:
                    score_rows.append(f"| {tag} | {noise:g} | {'finite' if finite else 'point dipole'} "
                                      f"(rts) | {tr.info['auto_source_score']:.3g} | "
                                      f"{tr.info['auto_source_threshold']:.3g} | {tr.info['source_model']} |")
            auto = tracks.get(("graph", "auto"))
            if auto is not None and "auto_source_score" in auto.info:
                score_rows.append(f"| {tag} | {noise:g} | {'finite' if finite else 'point dipole'} | "
                                  f"{auto.info['auto_source_score']:.3g} | {auto.info['auto_source_threshold']:.3g} | "
                                  f"{auto.info['auto_source_model']} |")
            if finite and ("graph", "multipole") in tracks:
                mul = tracks["graph", "multipole"]
                true_c = ph.cylinders_multipole(s.magnet, int(SHAPE_ORDERS.max()), zc)
                cells = []
                for k, order in enumerate(SHAPE_ORDERS):
                    unit = 1e3 ** (order - 1)          # m^(l-1) -> mm^(l-1)
                    cells.append(f"{mul.info[f'shape_c{order}'] * unit:.4g} +- "
                                 f"{mul.info[f'shape_c{order}_std'] * unit:.2g} / {true_c[order - 2] * unit:.4g}")
                # the graph's lever: the magnetic centre's offset ahead of the point the drag law moves
                lever = (f"{mul.info['lever_offset_m'] * 1e3:.2f} +- {mul.info['lever_offset_std_m'] * 1e3:.2f} / "
                         f"{zc * 1e3:.2f}" if "lever_offset_m" in mul.info else "-")
                c2 = f"{mul.info['drag_c2']:.3f}" if "drag_c2" in mul.info else "-"
                shape_rows.append(f"| {tag} | {noise:g} | graph multipole | " + " | ".join(cells)
                                  + f" | {lever} | {c2} |")
                print(shape_rows[-1], file=sys.stderr, flush=True)
    return rows, shape_rows, score_rows, q_rows, check_rows


def speed_table() -> list[str]:
    rng = np.random.default_rng(1)
    states = rng.normal(size=(25, 12))
    states[:, :3] *= 0.05
    states[:, 3:6] *= 500
    states[:, 6:9] += [2.0, 0, 0]
    states[:, 9:12] *= 100
    coils = load_scenario("afrl_projectile")
    from magfilter.layouts import load_layout
    co = load_layout(coils.layout)
    out = ["| model | coils | points per coil | voltages (us per state) | voltages + Jacobian (us per state) |",
           "|---|---|---|---|---|"]

    def best(fn, reps=20):
        fn()
        ts = []
        for _ in range(reps):
            t0 = time.perf_counter()
            fn()
            ts.append(time.perf_counter() - t0)
        return 1e6 * min(ts) / states.shape[0]

    out.append(f"| dipole (existing kernels) | point | 1 | "
               f"{best(lambda: ph.voltages_fast(states, co.position, co.axis, co.sensitivity)):.2f} | "
               f"{best(lambda: ph.jacobian_fast(states, co.position, co.axis, co.sensitivity)):.2f} |")
    for model, shape in (("dipole", None), ("multipole", ph.cylinder_multipole(0.15, 0.05, 5)),
                         ("cylinder", (0.15, 0.05))):
        for radius in (None, co.radius):
            me = ph.Measurement(co.position, co.axis, co.sensitivity, model, shape, radius,
                                order=None if radius is None else ph.disc_order(0.0126, 0.25)[0])
            out.append(f"| {model} | {'point' if radius is None else 'disc'} | {me.points.shape[1]} | "
                       f"{best(lambda: me.voltages(states)):.1f} | {best(lambda: me.jacobian(states)):.1f} |")
    return out


def warm_up() -> None:
    """Compile every kernel before anything is timed."""
    pos = np.array([[0.3, 0.1, 0.0], [0.0, 0.3, 0.1]])
    ax = np.eye(3)[:2]
    x = np.r_[0, 0, 0, 500, 0, 0, 2, 0, 0, 0, 10, 0][None].astype(float)
    for model, shape in (("dipole", None), ("multipole", np.zeros(4)), ("cylinder", (0.15, 0.05))):
        for radius in (None, np.full(2, 0.01)):
            me = ph.Measurement(pos, ax, np.ones(2), model, shape, radius, order=2)
            me.voltages(x)
            me.jacobian(x)


def main() -> None:
    quick = "--quick" in sys.argv
    methods = ["rts", "ukf", "graph"]
    if "--methods" in sys.argv:
        methods = sys.argv[sys.argv.index("--methods") + 1].split(",")
    warm_up()
    print("# Finite magnets and finite coils\n")
    print("Generated by `python benchmarks/finite_magnet.py`.\n")
    print(f"Methods run: {', '.join(methods)} (`--methods`).\n")
    print("## Multipole truncation against the exact cylinder\n")
    print("Largest relative error of the field, |B_multipole - B_cylinder| / |B_cylinder|, over 400 "
          "directions at distance r from the body's centre; the multipole has the cylinder's exact "
          "axial moments (`physics.cylinder_multipole`). Coils of the sand-target arrays are "
          "0.25-0.35 m from the line of flight.\n")
    print("\n".join(truncation_table()))
    order, err = ph.disc_order(0.0126, 0.25, tol=1e-7)
    print(f"\nDisc quadrature for 12.6 mm coils 0.25 m away: order {order} "
          f"({ph.disc_rule(order)[0].shape[0]} points), measured error {err:.1e} (tolerance 1e-7).\n")
    print("## Tracking\n")
    rows, shape_rows, score_rows, q_rows, check_rows = tracking_rows(quick, methods)
    print("\n".join(rows))
    print("\nrts and ukf take the shot's source model and coil discs (`kalman.source_model`: `dipole` is the "
          "point dipole over the discs, `cylinder` the shot's size).  Noise-free rows: rts and ukf track to "
          "within 0.01 mm, but their 95 % bands are too tight (coverage about 0.1): with no noise the "
          "channels' noise estimate is tiny and any residual model error (the disc quadrature's ~1e-8 of "
          "the signal) exceeds it; `[model] model_error` is the remedy, not measured here.  The graph solves "
          "the noise-free shots (its rows above); its noise-free bands are set by the channels' noise floor.  "
          "The graph's pre-trigger offsets are variables with the pre-trigger mean's 1/sqrt(n) prior "
          "(`[graph] pretrigger_offsets`); rts and ukf take them as exact.\n")
    print("\n## Estimated shape coefficients (graph, multipole) against the truth\n")
    print("Truth: the body's exact axial moments about its magnetic centre (`physics.cylinders_multipole`); "
          "c5 absorbs the higher orders the model leaves out.\n")
    print("\n".join(shape_rows))
    print("\n## What auto chooses (the score test at the dipole's solution)\n")
    print("\n".join(score_rows))
    if len(check_rows) > 2:
        print("\n## The given size against the data (`graph._given_size_check`)\n")
        print("The multipole of unknown shape solved from the cylinder's solution; twice its drop in error "
              "against chi^2 on its extra variables (0.999).\n")
        print("\n".join(check_rows))
    if len(q_rows) > 2:
        print("\n## The graph's moment process noise (`[graph] q_dipole_select`)\n")
        print("\n".join(q_rows))
    print("\n## Speed of the measurement kernels\n")
    print("\n".join(speed_table()))


if __name__ == "__main__":
    main()
