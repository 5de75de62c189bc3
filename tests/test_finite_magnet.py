"""Finite magnets end to end: layout and scenario keys, shot files, and the
factor graph's source models on a small AFRL-projectile shot."""

import dataclasses
import warnings

import numpy as np
import pytest

from magfilter.config import load_config
from magfilter.data import MagfilterError
from magfilter.estimators import common, run_method
from magfilter.estimators.graph import EVIDENCE_TOL
from magfilter.evaluate import track_errors
from magfilter.io import read_shot, write_shot, write_track
from magfilter.layouts import load_layout
from magfilter.physics import coil_voltages
from magfilter.scenario import load_scenario, simulate


def _shot(name="afrl_projectile", magnet=True, noise=0.001, rate=25e3):
    sc = load_scenario(name)
    sc = dataclasses.replace(sc, sample_rate=rate)
    if not magnet:
        sc = dataclasses.replace(sc, magnet=None, magnet_uniform=False)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return simulate(sc, noise=noise)


def test_layout_radius_and_files_round_trip(tmp_path, checker):
    coils = load_layout("scenarios/layouts/ten_disc.toml")
    assert coils.radius is not None and np.allclose(coils.radius, 0.0126)
    assert load_layout("ten").radius is None
    shot = _shot(rate=5e3)
    assert shot.magnet == (0.15, 0.05)
    write_shot(shot, tmp_path / "s.h5")
    back = read_shot(tmp_path / "s.h5")
    assert np.array_equal(back.coils.radius, coils.radius) and back.magnet == (0.15, 0.05)
    assert np.array_equal(back.voltage, shot.voltage)
    assert back.coils.subset([0, 4]).radius.shape == (2,)
    assert checker(tmp_path / "s.h5").returncode == 0


def test_a_bad_magnet_size_in_a_file_is_refused(tmp_path):
    import h5py

    shot = _shot(rate=5e3)
    write_shot(shot, tmp_path / "s.h5")
    with h5py.File(tmp_path / "s.h5", "a") as f:
        f.attrs["magnet_length"] = -0.1
    with pytest.raises(MagfilterError, match="magnet_length"):
        read_shot(tmp_path / "s.h5")


def test_scenario_magnet_keys(tmp_path):
    base = open(load_scenario("afrl_projectile").source).read()
    bad = base.replace("length = 0.15      # m", "length = -0.15")
    (tmp_path / "bad.toml").write_text(bad.replace('layout = "layouts/ten_disc.toml"', 'layout = "ten"'))
    with pytest.raises(MagfilterError, match="magnet"):
        load_scenario(tmp_path / "bad.toml")
    nosed = load_scenario("afrl_nosed")
    assert nosed.magnet.shape == (2, 4) and np.isclose(nosed.magnet[:, 3].sum(), 1.0) and not nosed.magnet_uniform
    shot = _shot("afrl_nosed", rate=5e3, noise=0.0)
    assert "magnet_length" not in shot.attrs and "truth_magnet" in shot.attrs
    # the finite body departs from the point dipole by far more than the noise
    dip = coil_voltages(shot.truth, shot.coils.position, shot.coils.axis, shot.coils.sensitivity)
    assert np.max(np.abs(dip - shot.voltage)) > 0.05 * np.max(np.ptp(shot.voltage, axis=0))


def test_config_source_key():
    assert load_config().model.source == "auto"
    with pytest.raises(MagfilterError, match=r"model\.source"):
        load_config(overrides={"model": {"source": "quadrupole"}})


@pytest.fixture(scope="module")
def shots():
    return _shot(), _shot(magnet=False)


def test_graph_models_on_a_finite_magnet(shots, tmp_path):
    """The exact cylinder (size given) and the multipole (size unknown, shape
    estimated) track a 50 x 150 mm body about as well as the same motion with
    a point dipole; the dipole model does not.  All at 25 kHz (the module's
    shots: cylinder 0.91x, multipole 0.88x the point dipole's error, dipole
    39x the cylinder's; see benchmarks/results/finite_magnet.md).  There the
    first pass's point-dipole filter on the finite body starts after the
    target, and the multipole used to run without the drag law (1.55x):
    the law's start now comes from the RTS chain through the backward
    extension (:func:`magfilter.estimators.trajectory.backward_gains`)."""
    finite25, point25 = shots
    ref = track_errors(point25, run_method(point25, "graph", {"model": {"source": "dipole"}}))
    out = {}
    for src in ("dipole", "cylinder", "multipole"):
        tr = run_method(finite25, "graph", {"model": {"source": src}})
        out[src] = (tr, track_errors(finite25, tr), ref)
    assert "backward extension's samples too" in out["multipole"][0].info["auto_drag_model"]
    assert out["cylinder"][1]["pos_rmse_mm"] < 1.1 * out["cylinder"][2]["pos_rmse_mm"] + 0.01
    assert out["multipole"][1]["pos_rmse_mm"] < 1.2 * out["multipole"][2]["pos_rmse_mm"] + 0.01
    assert out["dipole"][1]["pos_rmse_mm"] > 5 * out["cylinder"][1]["pos_rmse_mm"]
    for src in ("cylinder", "multipole"):
        assert out[src][1]["pos_coverage95"] >= 0.9
        # the moment's noise by the likelihood on both finite-body models (the
        # cylinder used to keep the configured value), at a maximum the walk
        # brackets: a value tried on each side, both of lower evidence
        tr = out[src][0]
        assert "maximum marginal likelihood" in tr.info["auto_q_dipole"]
        tried, ev = tr.info["q_dipole_tried"], tr.info["q_dipole_log_evidence"]
        q = tr.info["q_dipole"]
        assert np.any(tried < q) and np.any(tried > q) and np.all(ev <= EVIDENCE_TOL)   # (select_noise's rule)
    info = out["multipole"][0].info
    c3 = 0.15 ** 2 / 4 - 3 * 0.05 ** 2 / 16
    assert abs(info["shape_c3"] - c3) < 0.05 * c3 and info["shape_c3_std"] > 0
    # the graph estimates c3..c7; a uniform cylinder is fore-aft symmetric: c4 = c6 = 0
    assert all(np.isfinite(info[f"shape_c{o}"]) and info[f"shape_c{o}_std"] > 0 for o in range(3, 8))
    assert all(abs(info[f"shape_c{o}"]) < 4 * info[f"shape_c{o}_std"] for o in (4, 6))
    write_track(out["multipole"][0], tmp_path / "t.h5")


def _auto_graph(shot, monkeypatch):
    """The graph at ``[model] source = "auto"`` (the default) on ``shot``,
    its score test's bootstrap null with 6 draws instead of 24 (its cost: the
    body's score, in the thousands at 0.1 %, stands out of any null; the
    null's own tests are in test_source_null.py)."""
    monkeypatch.setattr(common, "SOURCE_NULL_DRAWS", 6)
    return run_method(shot, "graph")


# auto, one graph run a test (so that no run is repeated, whichever xdist worker runs which test)
def test_auto_source_model_is_the_cylinder_when_the_shot_gives_a_size(shots, monkeypatch):
    """auto: the shot's cylinder when it gives a size."""
    finite, _ = shots
    tr = _auto_graph(finite, monkeypatch)
    # (not a substring: the given-size check's fallback reads "multipole (... its cylinder ...)")
    assert tr.info["source_model"] == "cylinder" and tr.info["auto_source_model"].startswith("cylinder")


def test_auto_source_model_is_the_multipole_for_an_unsized_finite_body(shots, monkeypatch):
    """auto, no size given: the score test against its bootstrap null
    (graph._null_test) chooses the multipole for the finite body: its score
    stands out of both the chi-square threshold and the null's."""
    finite, _ = shots
    unsized = dataclasses.replace(finite, attrs={k: v for k, v in finite.attrs.items() if "magnet" not in k})
    tr = _auto_graph(unsized, monkeypatch)
    assert tr.info["auto_source_model"].startswith("multipole (") and tr.info["source_model"] == "multipole"
    assert tr.info["auto_source_model"].endswith(": both stand out)")
    assert tr.info["auto_source_score"] > tr.info["auto_source_null_threshold"] and "shape_c3_std" in tr.info
    assert tr.info["auto_source_null_draws"] == 6
    assert tr.info["auto_source_score"] > tr.info["auto_source_threshold"]


def test_auto_source_model_is_the_dipole_for_a_point(shots, monkeypatch):
    """auto, no size given: the score test keeps the dipole for a point
    dipole (its score under the threshold)."""
    _, point = shots
    tr = _auto_graph(point, monkeypatch)
    assert tr.info["auto_source_model"].startswith("dipole (") and tr.info["source_model"] == "dipole"
    assert tr.info["auto_source_score"] < tr.info["auto_source_threshold"] and "auto_source_shape_c3_std" in tr.info


def test_the_drag_law_is_fitted_where_the_filter_starts_after_the_target():
    """A finite body tracked by the first pass's point dipole can start its
    filter after the exit plane (afrl_projectile 0.1 % seed 3 at 25 kHz:
    sample 168, exit crossing 147): the RTS chain from the filter's start
    covers no sample inside and ``mechanics.drag_law`` finds no law, so the
    graph's multipole used to run without it (1.55x the point dipole's
    error; session 15 started it from the track's speeds at the planes,
    ``track_drag_start``).  With the backward extension's gains
    (``trajectory.extend_backward``'s ``backward_gain``) the chain covers the
    crossing and the law is the RTS fit's: here a Poncelet pass with c0 = 0,
    c2 = 0.45 1/m, recovered to 1 %; without them there is none."""
    from types import SimpleNamespace

    from magfilter.estimators.graph import _drag_setup

    dt, c2, entry, exit_ = 4e-5, 0.45, -0.45, 0.45
    n = 120
    x = np.empty(n)
    v = np.empty(n)
    x[0], v[0] = -1.3, 1000.0
    for k in range(n - 1):
        # drag (-a = c2 v^2) only between the planes, integrated finely
        xk, vk = x[k], v[k]
        for _ in range(100):
            a = -c2 * vk ** 2 if entry < xk < exit_ else 0.0
            xk, vk = xk + vk * dt / 100, vk + a * dt / 100
        x[k + 1], v[k + 1] = xk, vk
    xs = np.zeros((n, 12))
    xs[:, 0], xs[:, 3], xs[:, 6] = x, v, 2.0
    ps = np.broadcast_to(np.eye(12) * 1e-8, (n, 12, 12)).copy()
    k0 = int(np.argmax(x > exit_)) + 10                  # the filter's first sample: after the exit
    run = SimpleNamespace(k0=k0, p=ps, p_prior=ps * 2.0, consider=None)
    shot = SimpleNamespace(entry_x=entry, exit_x=exit_, n_samples=n, time=np.arange(n) * dt)
    # the chain from the filter's start alone: no law, none kept
    frac, start, info = _drag_setup(shot, run, xs, ps, 0, n, through_only=True)
    assert frac is None and start is None and "does not cross" in info["auto_drag_model"]
    # the backward extension's chain (here independent samples, J = 0) from sample 0 on: the RTS fit's law
    frac, start, info = _drag_setup(shot, run, xs, ps, 0, n, through_only=True, back_gain=np.zeros((k0, 12, 12)))
    assert frac is not None, info
    inside = (x[:-1] > entry) & (x[1:] < exit_)
    assert np.all(frac[inside] > 0) and frac.sum() > 8
    assert abs(start[1] - c2) < 0.01 * c2 and abs(start[0]) < 0.01 * c2 * v[0] ** 2
    assert "backward extension's samples too" in info["auto_drag_model"]
