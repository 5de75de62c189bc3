"""The graph's lever (graph.LEVER): the magnetic centre tracked ``d`` ahead of
the point the drag law moves."""

from types import SimpleNamespace

import gtsam
import numpy as np
from conftest import small_shot

from magfilter.estimators import graph as G
from magfilter.estimators import run_method
from magfilter.physics import cylinder_multipole, cylinders_multipole

ENTRY, EXIT, C2, D = -0.15, 0.15, 0.47, 0.010


def _nosed_motion(rate: float = 100e3, d: float = D):
    """A reference point through a target (Poncelet's law, c0 = 0, between
    ENTRY and EXIT), its axis tilting from 1 deg as the square of the depth
    (to 15 deg at the exit, held after), and the magnetic centre ``d`` ahead
    on the axis: the states of the magnetic centre at ``rate``."""
    sub = 50
    h = 1.0 / rate / sub
    r, v = np.array([-0.35, 0.004, -0.01]), np.array([760.0, 0.0, 1.5])
    k_tilt, phi = np.radians(14.0) / (EXIT - ENTRY) ** 2, np.radians(60.0)

    def acc(r, v):
        if not ENTRY <= r[0] <= EXIT:
            return np.zeros(3)
        s = np.linalg.norm(v)
        return -C2 * s * v

    out = []
    while r[0] < 0.35:
        depth = np.clip(r[0] - ENTRY, 0.0, EXIT - ENTRY)
        th = np.radians(1.0) + k_tilt * depth ** 2
        thd = 2.0 * k_tilt * depth * v[0] if ENTRY < r[0] < EXIT else 0.0
        u = np.array([np.cos(th), np.sin(th) * np.cos(phi), np.sin(th) * np.sin(phi)])
        ud = np.array([-np.sin(th), np.cos(th) * np.cos(phi), np.cos(th) * np.sin(phi)]) * thd
        out.append(np.r_[r + d * u, v + d * ud, 2.0 * u, 2.0 * ud])
        for _ in range(sub):        # RK4 of the reference point
            k1v, k1r = acc(r, v), v
            k2v, k2r = acc(r + 0.5 * h * k1r, v + 0.5 * h * k1v), v + 0.5 * h * k1v
            k3v, k3r = acc(r + 0.5 * h * k2r, v + 0.5 * h * k2v), v + 0.5 * h * k2v
            k4v, k4r = acc(r + h * k3r, v + h * k3v), v + h * k3v
            r = r + h / 6 * (k1r + 2 * k2r + 2 * k3r + k4r)
            v = v + h / 6 * (k1v + 2 * k2v + 2 * k3v + k4v)
    return np.array(out), 1.0 / rate


def test_lever_reference_state_jacobian():
    """reference_state's Jacobian against central differences."""
    rng = np.random.default_rng(4)
    x = np.r_[rng.normal(size=3), 700 * rng.normal(size=3), rng.normal(size=3), 50 * rng.normal(size=3)]
    y, jx, jd = G.reference_state(x, 0.013)
    num = np.zeros((12, 12))
    for i in range(12):
        e = np.zeros(12)
        e[i] = 1e-6 * max(1.0, abs(x[i]))
        num[:, i] = (G.reference_state(x + e, 0.013)[0] - G.reference_state(x - e, 0.013)[0]) / (2 * e[i])
    assert np.allclose(jx, num, rtol=1e-5, atol=1e-5 * np.abs(jx).max())
    assert np.allclose(jd, (G.reference_state(x, 0.014)[0] - G.reference_state(x, 0.012)[0]) / 0.002)
    assert np.allclose(y[0:3], x[0:3] - 0.013 * x[6:9] / np.linalg.norm(x[6:9]))


def test_lever_recovers_offset_and_drag_law():
    """The magnetic centre's positions and moments (10 um, the moment to
    1e-6) of a body whose reference point, 10 mm behind, obeys the drag law:
    the lever's motion factors give back the 10 mm and c2 (with the drag law
    applied at the tracked point, its window 13 us early and the axis's
    rotation unmodelled, the graph's c2 came out 0.42-0.43 on afrl_nosed, finite_magnet.md session 9)."""
    states, dt = _nosed_motion()
    n = len(states)
    scale = np.r_[np.full(3, 1e-4), np.full(3, 1.0), np.full(3, 1e-4), np.full(3, 1.0)]
    sig = np.r_[np.full(3, 1e-5), np.full(3, 1e3), np.full(3, 1e-6), np.full(3, 1e3)] / scale
    speed = np.linalg.norm(states[:, 3:6], axis=1)
    wide = G.inside_fractions(states[:, 0], speed, ENTRY - G.WINDOW_MARGIN, EXIT + G.WINDOW_MARGIN, 10.0) > 0
    g, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    for k in range(n):
        g.add(gtsam.PriorFactorVector(G.X(k), states[k] / scale, gtsam.noiseModel.Diagonal.Sigmas(sig)))
        start = states[k].copy()
        start[3:6] = states[k, 3:6] + np.array([5.0, -1.0, 1.0])    # velocities not given
        values.insert(G.X(k), start / scale)
        if k:
            f, q = G._scaled_dynamics(dt, 10.0, 1e6, scale, scale)
            g.add(G._lever_motion_factor(k - 1, f, q, dt, (ENTRY, EXIT), scale, scale) if wide[k - 1]
                  else G._motion_factor(k - 1, f, q))
    g.add(gtsam.PriorFactorVector(G.DRAG, np.zeros(2), gtsam.noiseModel.Isotropic.Sigma(2, G.DRAG_PRIOR)))
    g.add(gtsam.PriorFactorVector(G.LEVER, np.zeros(1), gtsam.noiseModel.Isotropic.Sigma(1, G.LEVER_PRIOR)))
    values.insert(G.DRAG, np.array([0.0, 0.40]) / G.DRAG_SCALE)
    values.insert(G.LEVER, np.zeros(1))
    keys = [(G.X(k), 12) for k in range(n)] + [(G.DRAG, 2), (G.LEVER, 1)]
    out, _ = G.optimise(g, values, keys, max_iterations=30)
    d = float(out.atVector(G.LEVER)[0]) * G.LEVER_SCALE
    c0, c2 = out.atVector(G.DRAG) * G.DRAG_SCALE
    assert abs(d - D) < 0.5e-3, d
    assert abs(c2 - C2) < 0.005, c2


def test_lever_factors_foresee_the_crossing_moving_over_a_sample():
    """The window's edges as the graph builds them (``lever_edges``: ramps of
    ``WINDOW_RAMP`` samples' travel): the linearised lever factors foresee what
    a step of ``d`` by half a sample's travel does to them where the step moves
    the reference point's exit crossing into the interval before.  With a step
    edge that interval's fraction has no derivative (the linearisation
    foresees none of its change): on afrl_nosed at 1 % Levenberg-Marquardt then
    crept in ``d`` to its iteration cap (finite_magnet.md, session 11)."""
    states, dt = _nosed_motion()
    n = len(states)
    scale = np.r_[np.full(3, 1e-4), np.full(3, 1.0), np.full(3, 1e-4), np.full(3, 1.0)]
    ux = states[:, 6] / np.linalg.norm(states[:, 6:9], axis=1)
    xr = states[:, 0] - D * ux                          # the reference point at the true lever
    j = int(np.argmax(xr > EXIT))
    travel = xr[j] - xr[j - 1]
    edges = G.lever_edges(states[:, 0], ENTRY, EXIT)
    assert edges[:2] == (ENTRY, EXIT) and np.isclose(edges[3], G.WINDOW_RAMP * travel, rtol=0.05)
    d0 = D + (xr[j] - EXIT + 0.2 * travel) / ux[j]      # the crossing 0.2 samples after sample j
    step = -0.5 * travel / ux[j] / G.LEVER_SCALE        # moves it 0.3 samples before sample j
    values = gtsam.Values()
    for k in range(n):
        values.insert(G.X(k), states[k] / scale)
    values.insert(G.DRAG, np.array([0.0, C2]) / G.DRAG_SCALE)
    values.insert(G.LEVER, np.array([d0 / G.LEVER_SCALE]))
    moved = gtsam.Values(values)
    moved.update(G.LEVER, np.array([d0 / G.LEVER_SCALE + step]))
    f, q = G._scaled_dynamics(dt, 10.0, 1e6, scale, scale)
    change, miss = 0.0, 0.0
    for k in range(j - 4, j + 4):
        fac = G._lever_motion_factor(k, f, q, dt, edges, scale, scale)
        e0, e1 = fac.whitenedError(values), fac.whitenedError(moved)
        lin = fac.linearize(values)
        col = lin.getA()[:, 24]                         # keys x_k, x_k+1, the lever, the drag variable
        change += float(np.sum((e1 - e0) ** 2))
        miss += float(np.sum((e0 + col * step - e1) ** 2))
    assert np.sqrt(miss / change) < 0.1, np.sqrt(miss / change)


def _lever_setup(states: np.ndarray, dt: float, pos_sigma: float):
    """A ``setup`` for ``graph._lever_choice``: the lever graph of
    test_lever_recovers_offset_and_drag_law on ``states``, positions given to
    ``pos_sigma`` (m), the lever's prior std as asked."""
    n = len(states)
    scale = np.r_[np.full(3, 1e-4), np.full(3, 1.0), np.full(3, 1e-4), np.full(3, 1.0)]
    sig = np.r_[np.full(3, pos_sigma), np.full(3, 1e3), np.full(3, 1e-6), np.full(3, 1e3)] / scale
    speed = np.linalg.norm(states[:, 3:6], axis=1)
    wide = G.inside_fractions(states[:, 0], speed, ENTRY - G.WINDOW_MARGIN, EXIT + G.WINDOW_MARGIN, 10.0) > 0
    model = SimpleNamespace(calibrate=False, gains=False, source=None, weights=None)

    def setup(calibrate, gains, source, start=None, weights=None, q=None, lever=True, lever_prior=G.LEVER_PRIOR):
        g, values = gtsam.NonlinearFactorGraph(), gtsam.Values() if start is None else gtsam.Values(start)
        for k in range(n):
            g.add(gtsam.PriorFactorVector(G.X(k), states[k] / scale, gtsam.noiseModel.Diagonal.Sigmas(sig)))
            if start is None:
                x0 = states[k].copy()
                x0[3:6] += np.array([5.0, -1.0, 1.0])       # velocities not given
                values.insert(G.X(k), x0 / scale)
            if k:
                f, qq = G._scaled_dynamics(dt, 10.0, 1e6, scale, scale)
                g.add(G._lever_motion_factor(k - 1, f, qq, dt, (ENTRY, EXIT), scale, scale) if wide[k - 1]
                      else G._motion_factor(k - 1, f, qq))
        g.add(gtsam.PriorFactorVector(G.DRAG, np.zeros(2), gtsam.noiseModel.Isotropic.Sigma(2, G.DRAG_PRIOR)))
        g.add(gtsam.PriorFactorVector(G.LEVER, np.zeros(1), gtsam.noiseModel.Isotropic.Sigma(1, lever_prior)))
        if start is None:
            values.insert(G.DRAG, np.array([0.0, 0.40]) / G.DRAG_SCALE)
            values.insert(G.LEVER, np.zeros(1))
        keys = [(G.X(k), 12) for k in range(n)] + [(G.DRAG, 2), (G.LEVER, 1)]
        return model, g, values, keys, None

    return setup


def test_lever_held_at_zero_where_the_data_do_not_earn_it():
    """``graph._lever_choice``: a lever the data determine (10 mm, positions to
    10 um) stays estimated; a uniform body's (true 0, positions to 1 mm: d
    known to a few mm, far narrower than its 0.1 m prior but not away from
    0) is held at 0, the solution re-solved with it held (before session 16
    the graph kept every estimated lever: afrl_projectile at 35 kHz, 0.1 %,
    seed 3, 4.0 +- 1.9 mm against 0 and 1.44x the point dipole's error)."""
    for d_true, pos_sigma, kept in ((D, 1e-5, True), (0.0, 1e-3, False)):
        states, dt = _nosed_motion(d=d_true)
        setup = _lever_setup(states, dt, pos_sigma)
        model, g, values, keys, _ = setup(False, False, None)
        values, info = G.optimise(g, values, keys, max_iterations=30)
        (_, g2, v2, _, _, info2), said, elim = G._lever_choice(setup, (model, g, values, keys, None, info),
                                                                (10.0, 1e6), 30)
        # the elimination handed back for batch's marginals only where the solution is kept
        assert (elim is not None) == kept
        d_free = said["lever_free_offset_m"]
        assert np.isclose(d_free, float(values.atVector(G.LEVER)[0]) * G.LEVER_SCALE)
        assert said["auto_lever"].startswith("estimated" if kept else "held at 0"), said
        assert (said["lever_log_bayes_factor"] > 0) == kept
        d_out = float(v2.atVector(G.LEVER)[0]) * G.LEVER_SCALE
        if kept:
            assert v2 is values and abs(d_out - D) < 0.5e-3, d_out
        else:
            assert abs(d_out) < 1e-6 and said["lever_free_offset_std_m"] > 1e-4, said
            assert np.isclose(info2["final_error"], g2.error(v2))


class _Reached(Exception):
    """Raised by the spy of test_lever_test_option_reaches_the_choice."""


def test_lever_test_option_reaches_the_choice(monkeypatch):
    """``[graph] lever = "test"`` through a whole graph run (the config, the
    gate in ``batch``) reaches ``graph._lever_choice`` with the lever in the
    solution: afrl_projectile at 20 kHz, 0.1 %, the multipole of unknown
    shape (the lever variable with the drag law); the spy stops the run
    there, for time.  A broken option name or gate would run to the end."""
    calls = []

    def spy(setup, current, q, max_iterations, progress=False):
        calls.append(current[2].exists(G.LEVER))
        raise _Reached

    monkeypatch.setattr(G, "_lever_choice", spy)
    shot = small_shot("afrl_projectile", noise=0.001, rate=20e3, seed=3)
    try:
        run_method(shot, "graph", {"model": {"source": "multipole"}, "graph": {"lever": "test"}})
    except _Reached:
        pass
    assert calls == [True], calls


def test_lever_shape_prior_tells_a_nosed_body_from_a_uniform_one():
    """``graph.lever_shape_prior`` (``[graph] lever = "shape"``): afrl_nosed's
    two cylinders (its lever 10 mm, ``c_4`` determined) keep a prior wider
    than their lever; a uniform 50 x 150 mm body whose ``c_4`` the data put
    at 0 +- 1e-6 m^3 gets a prior under 1 mm (the data alone knew its lever
    to 1.9 mm and put it at 4 mm on afrl_projectile 35 kHz, 0.1 %, seed 3);
    a ``c_4`` not determined (1 % noise) leaves the lever its half-length
    (the test of session 16 held the nosed 1 % lever at 0: +6-8 %)."""
    rows = [[0.04, 0.05, 0.03, 0.6], [0.06, 0.04, -0.02, 0.4]]      # afrl_nosed's segments
    d_true = sum(r[2] * r[3] for r in rows)
    nosed = cylinders_multipole(rows, 5, d_true)                   # c2 .. c5 about the magnetic centre
    assert abs(nosed[0]) < 1e-12 and np.isclose(d_true, 0.010)
    assert G.lever_shape_prior(nosed[1], nosed[2], 2e-6) > 2.0 * d_true
    uniform = cylinder_multipole(0.15, 0.05, 5)
    assert G.lever_shape_prior(uniform[1], 0.0, 1e-6) < 1e-3
    # c4 undetermined: the half-length, sqrt(c3 + 3 D^2 / 16) = 75 mm for the 50 mm-wide body
    assert np.isclose(G.lever_shape_prior(uniform[1], 0.0, 1e-3), 0.075)
    assert G.lever_shape_prior(-1e-4, 0.0, 1e-6) == G.LEVER_PRIOR * G.LEVER_SCALE


def _with_shape(setup, c: np.ndarray, c_std: np.ndarray):
    """``setup`` with the shape variable, its data a prior ``c +- c_std``
    (physical units, c3 .. c7)."""
    def shaped(*a, **k):
        model, g, values, keys, rw = setup(*a, **k)
        g.add(gtsam.PriorFactorVector(G.SHAPE, c / G.SHAPE_SCALE,
                                      gtsam.noiseModel.Diagonal.Sigmas(c_std / G.SHAPE_SCALE)))
        if not values.exists(G.SHAPE):
            values.insert(G.SHAPE, c / G.SHAPE_SCALE)
        return model, g, values, keys + [(G.SHAPE, G.SHAPE_ORDERS.size)], rw

    return shaped


def test_lever_shape_choice_holds_a_symmetric_body_and_frees_a_nosed_one():
    """``graph._lever_shape_choice`` on the lever graph with positions to
    1 mm (the lever known to a few mm only, as at 1 % or a low rate): a body
    whose ``c_4`` is determined near 0 (uniform, true lever 0) has its lever
    pulled to under a third of the free estimate; a nosed one (``c_4`` of
    afrl_nosed, true lever 10 mm) keeps it within a tenth of its std."""
    for d_true, c3, c4 in ((0.0, 5.16e-3, 0.0), (D, 2.0e-3, -5.6e-5)):
        states, dt = _nosed_motion(d=d_true)
        c = np.array([c3, c4, 4e-6, 0.0, 0.0])
        setup = _with_shape(_lever_setup(states, dt, 1e-3), c, np.array([2e-5, 1e-6, 1e-6, 1e-7, 1e-8]))
        model, g, values, keys, _ = setup(False, False, None)
        values, info = G.optimise(g, values, keys, max_iterations=30)
        (_, g2, v2, _, _, info2), said, elim = G._lever_shape_choice(setup, (model, g, values, keys, None, info),
                                                                      (10.0, 1e6), 30)
        d_free, d_std = said["lever_free_offset_m"], said["lever_free_offset_std_m"]
        d_out = float(v2.atVector(G.LEVER)[0]) * G.LEVER_SCALE
        assert d_std > 1e-3, said
        if c4 == 0.0:
            assert said["lever_prior_m"] < 1e-3 and abs(d_out) < abs(d_free) / 3, said
            assert elim is None and np.isclose(info2["final_error"], g2.error(v2))
        else:
            assert said["lever_prior_m"] > 0.02 and abs(d_out - d_free) < 0.1 * d_std, (d_out, said)
