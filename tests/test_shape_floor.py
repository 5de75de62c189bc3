"""The least c_3 of a projectile (:func:`magfilter.physics.c3_floor`) and
its use in the source-model choice (:func:`magfilter.estimators.trajectory.multipole_earns_place`):
a multipole whose c_3 no body through the gun's bore can have keeps the dipole."""

import warnings

import numpy as np
import pytest
from conftest import sand_stop_shot

from magfilter.estimators import run_method
from magfilter.estimators.trajectory import SHAPE_LEAD_DEVIATIONS, c3_floor_z, multipole_earns_place, shortfall
from magfilter.physics import BORE_DIAMETER, SHAPE_PRIOR, SHAPE_SCALE, c3_floor, cylinders_multipole
from magfilter.scenario import load_scenario


def test_c3_floor_bounds_the_bodies_that_fit_through_the_bore_and_is_attained():
    """Every uniform cylinder up to the bore's diameter, and the finite
    scenarios' bodies, have c_3 above the floor; a thin short tube (the
    magnetisation on the rim of one cross-section) comes within 1 % of it,
    so the floor is the least c_3 and not a looser guess."""
    floor = c3_floor()
    assert floor == pytest.approx(-3.0 * BORE_DIAMETER ** 2 / 8.0)
    for length in np.linspace(1e-4, 0.3, 13):
        for diameter in np.linspace(1e-3, BORE_DIAMETER, 6):
            assert cylinders_multipole([[length, diameter, 0.0, 1.0]], 3)[1] > floor
    for name in ("afrl_projectile", "afrl_nosed", "small_magnet"):
        rows = load_scenario(name).magnet
        centre = float(np.sum(rows[:, 2] * rows[:, 3]))
        assert cylinders_multipole(rows, 3, centre)[1] > floor
    outer, inner, length = BORE_DIAMETER, 0.999 * BORE_DIAMETER, 1e-5
    ao, ai = outer ** 2, inner ** 2
    tube = [[length, outer, 0.0, ao / (ao - ai)], [length, inner, 0.0, -ai / (ao - ai)]]
    assert cylinders_multipole(tube, 3)[1] == pytest.approx(floor, rel=0.01)


def test_a_multipole_below_the_floor_keeps_the_dipole():
    """Eight-sensor sand_stop at 1 %, seed 0 (a point dipole): rts's multipole
    at the configured q_dipole had a cost drop of 182 and c_3 = -7.3e-3 m^2,
    9.7 deviations from 0: the Bayes factor and c_3's determination both
    passed, and the multipole was kept (its track's c2 error 42.6 % RMS over
    seeds 0-4).  That c_3 is 8.4 deviations below the floor: the dipole
    stays, and the track says why.  The nosed AFRL body's c_3 (positive, 8-10
    deviations) is untouched."""
    c3, c3_std = -7.32e-3, 7.56e-4
    cov = np.diag(np.r_[c3_std / SHAPE_SCALE[0], 2.6, 1.9] ** 2)
    z = c3_floor_z(c3, c3_std)
    assert z == pytest.approx((c3 + 0.375 * BORE_DIAMETER ** 2) / c3_std) and z < -SHAPE_LEAD_DEVIATIONS
    assert multipole_earns_place(182.3, cov, SHAPE_PRIOR, c3 / c3_std)[0]            # no floor: kept
    keep, _, occam, limit = multipole_earns_place(182.3, cov, SHAPE_PRIOR, c3 / c3_std, floor_z=z)
    assert not keep
    assert "gun's bore" in shortfall(182.3, limit, occam, c3 / c3_std, z)
    nosed = 9.0 * 1.0e-3, 1.0e-3
    assert multipole_earns_place(120.0, cov, SHAPE_PRIOR, 9.0, floor_z=c3_floor_z(*nosed))[0]
    # just above the floor by the deviations allowed: kept
    edge = c3_floor() - 0.99 * SHAPE_LEAD_DEVIATIONS * c3_std
    assert multipole_earns_place(182.3, cov, SHAPE_PRIOR, edge / c3_std, floor_z=c3_floor_z(edge, c3_std))[0]
    assert c3_floor_z(c3, 0.0) == np.inf


def test_sand_stop_at_1_percent_keeps_the_dipole():
    """Eight-sensor sand_stop at 1 %, seed 0 (a point dipole that stops in
    the sand), the record cut 8 ms after the stop and its samples at rest
    kept in rts's passes (``[ukf] smoother_rest = "keep"``, the default
    before session 12): the score test asks for
    the multipole (its statistic grows with the samples at rest: 8.5 to
    the stop + 0.2 ms, 60 to + 8 ms), whose passes lower the cost by 83
    with c_3 = -6.7e-3 m^2, 7.9 deviations from 0: the Bayes factor and
    c_3's determination pass.  No body through the bore has that c_3: the
    dipole's solution stays, and the drag law is the truth's (before the
    floor: the multipole)."""
    cut, sc, stop = sand_stop_shot(0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        # the samples at rest kept in the passes (they are what the test fits: with
        # them left out, the default since session 12, its statistic is below the threshold)
        tr = run_method(cut, "rts", {"ukf": {"smoother_rest": "keep"}}, progress=False)
    assert tr.info["auto_source_score"] > tr.info["auto_source_threshold"]
    assert tr.info["source_model"] == "dipole", tr.info["auto_source_model"]
    assert "gun's bore" in tr.info["auto_source_model"]
    assert tr.info["auto_source_c3_floor_z"] < -SHAPE_LEAD_DEVIATIONS
    m = tr.mechanics
    assert abs(m["c2"] - sc.drag) < 3.0 * m["c2_std"] and abs(m["c0"] - sc.c0) < 3.0 * m["c0_std"]
