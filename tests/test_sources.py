"""Source models beyond the point dipole, and disc-averaged coils: against
magpylib, finite differences and each other."""

import magpylib as magpy
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from magfilter import physics as ph

L, D = 0.15, 0.05          # the AFRL gun's projectile, m


def _magpy_cylinder(length, diameter, moment, centre=(0.0, 0.0, 0.0)):
    """magpylib's Cylinder with the same axis, centre and |m| = M V."""
    m = np.asarray(moment, float)
    u = m / np.linalg.norm(m)
    rot = Rotation.align_vectors([u], [[0.0, 0.0, 1.0]])[0]
    mag = np.linalg.norm(m) / (np.pi * diameter ** 2 / 4 * length)
    return magpy.magnet.Cylinder(magnetization=(0, 0, mag), dimension=(diameter, length),
                                 position=centre, orientation=rot)


def _outside_points(rng, n, gap_lo, gap_hi, u, length=L, diameter=D):
    """Points whose distance to the cylinder's surface (axis u, centred at 0)
    is between gap_lo and gap_hi."""
    out = []
    e1 = np.cross(u, [1.0, 0, 0] if abs(u[0]) < 0.9 else [0, 1.0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(u, e1)
    while len(out) < n:
        z, rho = rng.uniform(-1, 1) * (length / 2 + gap_hi), rng.uniform(0, diameter / 2 + gap_hi)
        dz, dr = max(abs(z) - length / 2, 0.0), max(rho - diameter / 2, 0.0)
        gap = np.hypot(dz, dr)
        if gap_lo <= gap <= gap_hi:
            phi = rng.uniform(0, 2 * np.pi)
            out.append(z * u + rho * (np.cos(phi) * e1 + np.sin(phi) * e2))
    return np.array(out)


@pytest.mark.parametrize("gap", [(0.5 * D, 1.5 * D), (10 * L, 20 * L)], ids=["near", "far"])
def test_cylinder_matches_magpylib(gap):
    rng = np.random.default_rng(3)
    m = np.array([0.4, -1.1, 1.6])
    u = m / np.linalg.norm(m)
    pts = _outside_points(rng, 60, *gap, u)
    ours = ph.source_field(pts, np.zeros(3), m, "cylinder", (L, D))
    ref = _magpy_cylinder(L, D, m).getB(pts)
    rel = np.linalg.norm(ours - ref, axis=1) / np.linalg.norm(ref, axis=1)
    assert rel.max() < 1e-6


def test_coaxial_cylinders_are_a_sum_of_magpylib_cylinders():
    """A non-uniform body: coaxial cylinders of different strength, off centre."""
    rng = np.random.default_rng(4)
    m = np.array([1.8, 0.3, -0.2])
    u = m / np.linalg.norm(m)
    p = np.array([0.01, -0.02, 0.03])
    rows = np.array([[0.05, 0.05, 0.05, 0.6], [0.1, 0.04, -0.025, 0.4]])
    pts = p + _outside_points(rng, 40, 0.05, 0.1, u, 0.2, 0.05)
    ours = ph.source_field(pts, p, m, "cylinder", rows)
    ref = sum(_magpy_cylinder(r[0], r[1], r[3] * m, p + r[2] * u).getB(pts) for r in rows)
    rel = np.linalg.norm(ours - ref, axis=1) / np.linalg.norm(ref, axis=1)
    assert rel.max() < 1e-6


def test_dipole_model_equals_the_dipole_kernels():
    from test_physics import _random_setup

    state, pos, axis, sens = _random_setup(n=5, c=9)
    me = ph.Measurement(pos, axis, sens)
    v, j, _ = me.jacobian(state)
    ref_v = ph.coil_voltages(state, pos, axis, sens)
    assert np.allclose(v, ref_v, rtol=1e-12, atol=1e-13 * np.abs(ref_v).max())
    ref_j = ph.voltage_jacobian(state, pos, axis, sens)
    assert np.allclose(j, ref_j, rtol=1e-10, atol=1e-12 * np.abs(ref_j).max())


def _setup(seed=5, n=3, c=8, distance=0.3):
    rng = np.random.default_rng(seed)
    state = rng.normal(size=(n, 12))
    state[:, :3] *= 0.02
    state[:, 3:6] *= 500.0
    state[:, 6:9] *= 2.0
    state[:, 9:12] *= 300.0
    dirs = rng.normal(size=(c, 3))
    pos = distance * dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
    axis = rng.normal(size=(c, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    return state, pos, axis, rng.uniform(0.05, 0.2, c)


MODELS = [("multipole", (0.012, 0.005, -0.0004, 2e-5, 1e-6, 5e-7)), ("cylinder", (L, D)),
          ("cylinder", [[0.05, 0.05, 0.05, 0.6], [0.1, 0.04, -0.025, 0.4]])]


@pytest.mark.parametrize("model,shape", MODELS, ids=["multipole", "cylinder", "two-cylinders"])
@pytest.mark.parametrize("radius", [None, 0.0126], ids=["point", "disc"])
def test_jacobian_against_finite_differences(model, shape, radius):
    state, pos, axis, sens = _setup()
    me = ph.Measurement(pos, axis, sens, model, shape, None if radius is None else np.full(len(sens), radius))
    v, j, jp = me.jacobian(state)
    assert np.array_equal(v, me.voltages(state))
    for c in range(12):
        h = 1e-6 * max(1.0, np.abs(state[:, c]).max())
        e = np.zeros(12)
        e[c] = h
        fd = (me.voltages(state + e) - me.voltages(state - e)) / (2 * h)
        assert np.allclose(j[..., c], fd, rtol=1e-6, atol=1e-7 * np.abs(j[..., c]).max())
    for q in range(me.n_params):
        sh = np.array(shape, float)
        e = np.zeros_like(sh)
        e[q] = 1e-4
        fd = (me.with_shape(sh + e).voltages(state) - me.with_shape(sh - e).voltages(state)) / 2e-4
        assert np.allclose(jp[..., q], fd, rtol=1e-8, atol=1e-10 * np.abs(fd).max())


@pytest.mark.parametrize("model,shape", MODELS[:2], ids=["multipole", "cylinder"])
def test_voltage_is_minus_the_flux_rate_along_a_motion(model, shape):
    """V = -s d/dt (a.B) with the body moving, turning and changing strength."""
    state, pos, axis, sens = _setup(n=1)
    x = state[0]
    me = ph.Measurement(pos, axis, sens, model, shape)

    def flux(t):
        b = ph.source_field(pos, x[:3] + x[3:6] * t, x[6:9] + x[9:12] * t, model, shape)
        return np.sum(b * axis, axis=1)

    def central(h):
        return (flux(h) - flux(-h)) / (2 * h)

    h = 2e-6
    rate = (4 * central(h / 2) - central(h)) / 3
    v = me.voltages(x[None])[0]
    assert np.allclose(v, -sens * rate, rtol=1e-6, atol=1e-7 * np.abs(v).max())


def test_multipole_converges_to_the_cylinder_with_distance_and_order():
    """The cylinder's exact axial moments: the truncation error of order l falls
    as (L / 2r)^(l+1) relative to the dipole field (table in
    benchmarks/results/finite_magnet.md)."""
    rng = np.random.default_rng(6)
    dirs = rng.normal(size=(100, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    m = np.array([0.0, 0.0, 2.0])
    errors = {}
    for r in (0.3, 1.0):
        ex = ph.source_field(dirs * r, np.zeros(3), m, "cylinder", (L, D))
        for order in (1, 3, 5, 7):
            b = ph.source_field(dirs * r, np.zeros(3), m, "multipole", ph.cylinder_multipole(L, D, order)[:order - 1])
            errors[r, order] = np.abs(b - ex).max() / np.abs(ex).max()
    for r in (0.3, 1.0):
        assert errors[r, 1] > errors[r, 3] > errors[r, 5] > errors[r, 7]
    for order in (1, 3, 5, 7):
        ratio = errors[0.3, order] / errors[1.0, order]
        assert 0.5 * (1 / 0.3) ** (order + 1) < ratio < 2.0 * (1 / 0.3) ** (order + 1)
    assert errors[1.0, 5] < 1e-6
    assert errors[1.0, 7] < 1e-8


def test_disc_average_matches_a_dense_magpylib_average():
    """The chosen quadrature order against a 40 x 64 midpoint average of
    magpylib's field over each coil's disc (12.6 mm radius, 0.25 m away)."""
    radius = 0.0126
    order, err = ph.disc_order(radius, 0.25, tol=1e-7)
    assert err <= 1e-7 and order >= 2
    rng = np.random.default_rng(7)
    m = np.array([2.0, 0.2, -0.1])
    cyl = _magpy_cylinder(L, D, m)
    c = 6
    dirs = rng.normal(size=(c, 3))
    pos = 0.25 * dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
    axis = rng.normal(size=(c, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    pts, w = ph.coil_points(pos, axis, np.full(c, radius), order)
    b = np.stack([ph.source_field(pts[k], np.zeros(3), m, "cylinder", (L, D)) for k in range(c)])
    ours = np.einsum("cqj,cj,cq->c", b, axis, w)
    # independent: midpoint rule in s^2 (uniform in area) and angle
    ns, na = 40, 64
    s = radius * np.sqrt((np.arange(ns) + 0.5) / ns)
    ang = 2 * np.pi * (np.arange(na) + 0.5) / na
    e1 = np.cross(axis, [1.0, 0, 0])
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = np.cross(axis, e1)
    ref = np.empty(c)
    for k in range(c):
        grid = (pos[k] + s[:, None, None] * (np.cos(ang)[None, :, None] * e1[k] + np.sin(ang)[None, :, None] * e2[k]))
        ref[k] = np.mean(cyl.getB(grid.reshape(-1, 3)) @ axis[k])
    centre = np.einsum("cj,cj->c", cyl.getB(pos), axis)
    assert np.max(np.abs(ours - ref)) < 1e-6 * np.max(np.abs(ref))
    # and the averaging matters at this size: the centre alone is further off
    assert np.max(np.abs(centre - ref)) > 100 * np.max(np.abs(ours - ref))


def test_disc_rule_integrates_polynomials_exactly():
    for order in (1, 2, 3):
        xy, w = ph.disc_rule(order)
        assert np.isclose(w.sum(), 1.0)
        x, y = xy[:, 0], xy[:, 1]
        deg = 2 * order + 1
        for i in range(deg + 1):
            for j in range(deg + 1 - i):
                exact = 0.0
                if i % 2 == 0 and j % 2 == 0:
                    from math import gamma
                    # mean over the unit disc of x^i y^j
                    exact = (2 * gamma((i + 1) / 2) * gamma((j + 1) / 2) / gamma((i + j + 4) / 2) / (i + j + 2)
                             * (i + j + 2) / 2) / np.pi
                assert abs(np.sum(w * x ** i * y ** j) - exact) < 1e-13, (order, i, j)


def test_coaxial_multipole_about_the_magnetic_centre():
    """c_2 vanishes about the magnetisation's centroid, and the moments of
    coaxial cylinders converge to their exact field far away."""
    rows = np.array([[0.04, 0.05, 0.03, 0.6], [0.06, 0.04, -0.02, 0.4]])
    zc = float(np.sum(rows[:, 2] * rows[:, 3]))
    assert np.isclose(ph.cylinders_multipole(rows, 2, 0.0)[0], 2 * zc)
    assert abs(ph.cylinders_multipole(rows, 2, zc)[0]) < 1e-15
    assert np.allclose(ph.cylinders_multipole([[L, D, 0.0, 1.0]], 5), ph.cylinder_multipole(L, D, 5))
    rng = np.random.default_rng(8)
    dirs = rng.normal(size=(50, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    m = np.array([0.0, 0.0, 2.0])
    centre = np.array([0.0, 0.0, zc])
    ex = ph.source_field(dirs * 1.0, np.zeros(3), m, "cylinder", rows)
    err = [np.abs(ph.source_field(dirs, centre, m, "multipole", ph.cylinders_multipole(rows, o, zc)) - ex).max()
           for o in (3, 5)]
    assert err[1] < 0.01 * err[0] and err[1] < 1e-6 * np.abs(ex).max()
