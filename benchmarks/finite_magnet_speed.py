"""rts's cost per shot (issue 11's "rts cost", issue 13's speed cost): CPU
seconds of one ``run_method(shot, "rts", ...)`` after a warm-up run of the
same call (compiled kernels loaded), best of ``--reps`` (default 1).

Rows: the AFRL projectile (ten sensors, 30 coils of 12.6 mm radius, 50 kHz,
0.1 % noise) with a point dipole (``[model] source = "dipole"``, over the
coil discs) and as a 50 x 150 mm body with its size given (``cylinder``),
and without it (``multipole``: the smoother estimates the shape; ``auto``:
its score test chooses); straight_yaw and complex_manoeuvre (point coils,
0.1 %) with ``dipole`` and ``auto``.  Run the same script with another
tree first on ``PYTHONPATH`` for its "before" figures (on a tree without
the shape unknowns ``multipole`` and ``auto`` are the dipole).

Usage: python benchmarks/finite_magnet_speed.py [--reps N] [--rows a,b]   (prints markdown)
"""

import dataclasses
import sys
import time
import warnings

from provenance import commit as provenance_commit

from magfilter.estimators import run_method
from magfilter.evaluate import track_errors
from magfilter.scenario import load_scenario, simulate

warnings.simplefilter("ignore")

ROWS = [("afrl_projectile", "point", "dipole"), ("afrl_projectile", "finite", "cylinder"),
        ("afrl_projectile", "unsized", "multipole"), ("afrl_projectile", "unsized", "auto"),
        ("straight_yaw", "point", "dipole"), ("straight_yaw", "point", "auto"),
        ("complex_manoeuvre", "point", "dipole"), ("complex_manoeuvre", "point", "auto")]


def shot_of(name: str, kind: str):
    sc = load_scenario(name)
    if kind == "point" and sc.magnet is not None:
        sc = dataclasses.replace(sc, magnet=None, magnet_uniform=False)
    shot = simulate(sc, noise=0.001)
    if kind == "unsized":
        shot = dataclasses.replace(shot, attrs={k: v for k, v in shot.attrs.items() if "magnet" not in k})
    return shot


def main() -> None:
    reps = int(sys.argv[sys.argv.index("--reps") + 1]) if "--reps" in sys.argv else 1
    want = sys.argv[sys.argv.index("--rows") + 1].split(",") if "--rows" in sys.argv else None
    commit = provenance_commit()
    print(f"rts CPU seconds per shot, code at {commit}, best of {reps} after a warm-up\n")
    print("| shot | magnet | source | CPU s | pos RMSE (mm) | 95 % coverage | source used |")
    print("|---|---|---|---|---|---|---|")
    for name, kind, src in ROWS:
        if want is not None and f"{name}:{src}" not in want:
            continue
        shot = shot_of(name, kind)
        cfg = {"model": {"source": src}}
        run_method(shot, "rts", cfg)
        best, tr = float("inf"), None
        for _ in range(reps):
            c0 = time.process_time()
            tr = run_method(shot, "rts", cfg)
            best = min(best, time.process_time() - c0)
        e = track_errors(shot, tr)
        print(f"| {name} | {kind} | {src} | {best:.2f} | {e['pos_rmse_mm']:.4f} | {e['pos_coverage95']:.2f} | "
              f"{tr.info.get('source_model')} |", flush=True)


if __name__ == "__main__":
    main()
