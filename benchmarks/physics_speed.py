"""Time to evaluate all coil voltages and their Jacobian: 25 states x 30 coils
(the UKF's sigma points over the ten-sensor array), numpy vs compiled.

Usage: python benchmarks/physics_speed.py   (prints a markdown table)
"""

import timeit

import numpy as np

from magfilter import physics as ph
from magfilter.layouts import load_layout


def main() -> None:
    coils = load_layout("ten")
    rng = np.random.default_rng(0)
    states = np.tile(np.r_[0.05, 0.01, -0.02, 700.0, 0, 5.0, 1.9, 0.3, 0.1, 50.0, -80.0, 20.0], (25, 1))
    states += rng.normal(size=states.shape) * np.r_[[0.003] * 3, [10.0] * 3, [0.02] * 3, [20.0] * 3]
    pos, ax, s = coils.position, coils.axis, coils.sensitivity
    pos_t, ax_t = np.ascontiguousarray(pos.T), np.ascontiguousarray(ax.T)
    v_out, j_out = np.empty((25, 30)), np.empty((25, 30, 12))
    ph.voltages_kernel(states, pos_t, ax_t, s, v_out)
    ph.jacobian_kernel(states, pos_t, ax_t, s, j_out)
    cases = [
        ("voltages", "numpy", lambda: ph.coil_voltages(states, pos, ax, s)),
        ("voltages", "compiled (numba)", lambda: ph.voltages_kernel(states, pos_t, ax_t, s, v_out)),
        ("Jacobian", "numpy", lambda: ph.voltage_jacobian(states, pos, ax, s)),
        ("Jacobian", "compiled (numba)", lambda: ph.jacobian_kernel(states, pos_t, ax_t, s, j_out)),
    ]
    print("| quantity (25 states x 30 coils) | implementation | time per call (us) |")
    print("|---|---|---|")
    for what, impl, fn in cases:
        n = 200 if impl == "numpy" else 20000
        best = min(timeit.repeat(fn, number=n, repeat=5)) / n
        print(f"| {what} | {impl} | {best * 1e6:.2f} |")


if __name__ == "__main__":
    main()
