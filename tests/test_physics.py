"""Physics: against magpylib, finite differences, and its symmetries."""

import magpylib as magpy
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from magfilter import physics as ph


def _random_setup(n=6, c=9, seed=7, min_distance=0.1):
    """Random states and coils, the same whatever order the tests run in (each
    call its own generator), every coil at least ``min_distance`` from every
    dipole (the field is singular at the dipole; real coils are further)."""
    rng = np.random.default_rng(seed)
    state = rng.normal(size=(n, 12))
    state[:, 3:6] *= 800.0
    state[:, 9:12] *= 300.0
    pos = np.empty((0, 3))
    while pos.shape[0] < c:
        p = rng.normal(size=3) * 0.3 + np.array([0.0, 0.6, 0.0])
        if np.min(np.linalg.norm(state[:, :3] - p, axis=1)) >= min_distance:
            pos = np.vstack([pos, p])
    axis = rng.normal(size=(c, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    sens = rng.uniform(0.05, 0.2, c)
    return state, pos, axis, sens


def test_field_matches_magpylib_dipole():
    state, pos, _, _ = _random_setup()
    ours = ph.dipole_field(pos, state[:, :3], state[:, 6:9])
    for i in range(state.shape[0]):
        ref = magpy.misc.Dipole(moment=state[i, 6:9], position=state[i, :3]).getB(pos)
        rel = np.abs(ours[i] - ref) / np.max(np.abs(ref))
        assert np.max(rel) < 1e-9


def test_gradient_against_finite_differences():
    state, pos, _, _ = _random_setup()
    g = ph.field_gradient(pos, state[:, :3], state[:, 6:9])
    h = 1e-6
    for j in range(3):
        e = np.zeros(3)
        e[j] = h
        fd = (ph.dipole_field(pos + e, state[:, :3], state[:, 6:9])
              - ph.dipole_field(pos - e, state[:, :3], state[:, 6:9])) / (2 * h)
        assert np.allclose(g[..., j], fd, rtol=1e-6, atol=1e-8 * np.abs(g).max())
    assert np.allclose(g, np.swapaxes(g, -1, -2))
    assert np.allclose(np.trace(g, axis1=-2, axis2=-1), 0.0, atol=1e-12 * np.abs(g).max())


def test_field_rate_is_the_time_derivative_along_a_motion():
    """dB/dt from the state equals the numerical derivative of B(p(t), m(t))."""
    state, pos, _, _ = _random_setup(n=1)
    x = state[0]
    h = 2e-7

    def b_at(t):
        return ph.dipole_field(pos, (x[:3] + x[3:6] * t)[None], (x[6:9] + x[9:12] * t)[None])[0]

    def central(step):
        return (b_at(step) - b_at(-step)) / (2 * step)

    fd = (4 * central(h / 2) - central(h)) / 3      # Richardson: error O(h^4), not O(h^2)
    assert np.allclose(ph.field_rate(x[None], pos)[0], fd, rtol=1e-6, atol=1e-9 * np.abs(fd).max())


def test_voltage_jacobian_against_finite_differences():
    state, pos, axis, sens = _random_setup()
    jac = ph.voltage_jacobian(state, pos, axis, sens)
    for j in range(12):
        h = 1e-6 * max(1.0, np.abs(state[:, j]).max())
        e = np.zeros(12)
        e[j] = h
        fd = (ph.coil_voltages(state + e, pos, axis, sens) - ph.coil_voltages(state - e, pos, axis, sens)) / (2 * h)
        assert np.allclose(jac[..., j], fd, rtol=1e-5, atol=1e-7 * np.abs(fd).max() + 1e-300)


def test_flux_jacobian_against_finite_differences():
    state, pos, axis, _ = _random_setup()
    p, m = state[:, :3], state[:, 6:9]
    jac = ph.flux_density_jacobian(p, m, pos, axis)
    pm = np.concatenate([p, m], axis=1)
    for j in range(6):
        e = np.zeros(6)
        e[j] = 1e-6
        fp = ph.coil_flux_density((pm + e)[:, :3], (pm + e)[:, 3:], pos, axis)
        fm = ph.coil_flux_density((pm - e)[:, :3], (pm - e)[:, 3:], pos, axis)
        assert np.allclose(jac[..., j], (fp - fm) / 2e-6, rtol=1e-5, atol=1e-7 * np.abs(jac).max())


def test_compiled_kernels_equal_numpy():
    state, pos, axis, sens = _random_setup(n=25, c=30)
    v = ph.coil_voltages(state, pos, axis, sens)
    assert np.allclose(ph.voltages_fast(state, pos, axis, sens), v, rtol=1e-12, atol=1e-14 * np.abs(v).max())
    j = ph.voltage_jacobian(state, pos, axis, sens)
    assert np.allclose(ph.jacobian_fast(state, pos, axis, sens), j, rtol=1e-12, atol=1e-14 * np.abs(j).max())
    out = np.empty(30)
    ph.flux_kernel(state[0, :3].copy(), state[0, 6:9].copy(), pos, axis, out)
    ref = ph.coil_flux_density(state[:1, :3], state[:1, 6:9], pos, axis)[0]
    assert np.allclose(out, ref, rtol=1e-12, atol=1e-14 * np.abs(ref).max())


def test_compiled_reference_voltages_equal_numpy():
    # far_field_offsets takes the compiled form of the reference: its offsets must not move.
    # The kernel repeats numpy's operations in numpy's order, so on numpy's X86_V2 build (whose
    # einsum sums (g0 v0 + g2 v2) + g1 v1, unfused) the two are equal to the bit; another build
    # (FMA, four lanes) may sum in another order, so the check is to a few ulps of the largest value
    for seed in range(6):
        state, pos, axis, sens = _random_setup(n=400, c=30, seed=seed, min_distance=0.01)
        state[::7, 9:12] = 0.0                      # zero rates, and a far dipole
        state[3, :3] = [0.0, -3.5, 0.0]
        got, ref = ph.coil_voltages_compiled(state, pos, axis, sens), ph.coil_voltages(state, pos, axis, sens)
        np.testing.assert_allclose(got, ref, rtol=1e-14, atol=1e-15 * np.abs(ref).max())
    # a coil at the dipole: the same non-finite values
    state, pos, axis, sens = _random_setup(n=3, c=4, seed=1)
    state[0, :3] = pos[0]
    got, ref = ph.coil_voltages_compiled(state, pos, axis, sens), ph.coil_voltages(state, pos, axis, sens)
    assert np.array_equal(np.isfinite(got), np.isfinite(ref))
    np.testing.assert_allclose(got[np.isfinite(ref)], ref[np.isfinite(ref)], rtol=1e-14,
                               atol=1e-15 * np.abs(ref[np.isfinite(ref)]).max())


finite = st.floats(-1.0, 1.0, allow_nan=False)


@settings(max_examples=60, deadline=None)
@given(st.lists(finite, min_size=6, max_size=6), st.floats(0.1, 10.0), st.floats(0.2, 5.0))
def test_linear_in_moment_and_inverse_cube(vals, a, k):
    m1, m2 = np.array(vals[:3]), np.array(vals[3:])
    pos = np.array([[0.3, 0.4, -0.2], [-0.5, 0.1, 0.35]])
    p = np.zeros((1, 3))
    b1, b2 = ph.dipole_field(pos, p, m1[None]), ph.dipole_field(pos, p, m2[None])
    b12 = ph.dipole_field(pos, p, (a * m1 + m2)[None])
    tol = 1e-12 * (np.abs(a * b1).max() + np.abs(b2).max() + 1e-30)
    assert np.allclose(b12, a * b1 + b2, atol=tol, rtol=0)
    # scaling all distances by k scales the field by k^-3
    bk = ph.dipole_field(k * pos, p, m1[None])
    assert np.allclose(bk * k ** 3, b1, atol=1e-12 * (np.abs(b1).max() + 1e-30), rtol=0)
