"""Coil arrays, layouts, scenarios, shot and track files, angles."""

import dataclasses

import h5py
import numpy as np
import pytest
from conftest import LAYOUTS, SCENARIOS, small_shot

from magfilter.angles import angle_std, derived_angles, finish_track, wrap
from magfilter.data import CoilArray, MagfilterError, Track
from magfilter.io import read_shot, read_track, write_shot, write_track
from magfilter.layouts import load_layout
from magfilter.scenario import load_scenario, simulate, truth_state


@pytest.mark.parametrize("name,count", [("six", 18), ("eight", 24), ("ten", 30), ("twelve", 36)])
def test_builtin_layouts(name, count):
    c = load_layout(name)
    assert len(c) == count
    assert np.allclose(np.linalg.norm(c.axis, axis=1), 1.0)
    assert len(np.unique(c.sensor)) == count // 3


def test_coil_array_validation():
    pos = np.zeros((2, 3))
    ax = np.array([[1.0, 0, 0], [0, 1.0, 0]])
    CoilArray.create(pos, ax, 10, 1e-4)
    with pytest.raises(MagfilterError, match="unit vectors"):
        CoilArray.create(pos, ax * 2, 10, 1e-4)
    with pytest.raises(MagfilterError, match="positive"):
        CoilArray.create(pos, ax, [10, -1], 1e-4)
    with pytest.raises(MagfilterError, match="one place and one axis"):
        CoilArray.create(pos, np.array([[1.0, 0, 0], [-1.0, 0, 0]]), 10, 1e-4)


def test_user_layout_file(tmp_path):
    f = tmp_path / "mine.toml"
    f.write_text('[coil]\nturns = 100\narea = 1e-4\n[[sensor]]\nposition = [0, 0.3, 0]\n'
                 '[[channel]]\nname = "extra"\nposition = [0.1, 0.3, 0]\naxis = [0, 0, 2]\npolarity = -1\n')
    c = load_layout(f)
    assert len(c) == 4 and c.name[-1] == "extra" and c.gain[-1] == -1.0
    assert np.allclose(c.axis[-1], [0, 0, 1])
    f.write_text('[[sensor]]\nposition = [0, 0.3, 0]\nturns = 1\narea = 1\ncolour = "red"\n')
    with pytest.raises(MagfilterError, match="colour: unknown key"):
        load_layout(f)


def test_truth_rates_are_derivatives():
    """Velocity and dipole rate of the truth equal the derivative of position and moment."""
    for name in SCENARIOS:
        sc = load_scenario(name)
        t = np.linspace(0.2, 0.8, 7) * sc.duration
        h = 1e-8
        d = (truth_state(sc, t + h) - truth_state(sc, t - h)) / (2 * h)
        x = truth_state(sc, t)
        assert np.allclose(d[:, 0:3], x[:, 3:6], rtol=1e-5, atol=1e-4), name
        assert np.allclose(d[:, 6:9], x[:, 9:12], rtol=1e-5, atol=1e-3 * np.abs(x[:, 9:12]).max() + 1e-6), name


def test_sand_target_scenario_is_as_specified():
    shot = small_shot("sand_target")
    x = shot.truth
    ang = derived_angles(x)
    speed = np.linalg.norm(x[:, 3:6], axis=1)
    k_in = np.argmax(x[:, 0] >= shot.entry_x)
    k_out = np.argmax(x[:, 0] >= shot.exit_x)
    assert abs(speed[k_in] - 760) < 5 and speed[k_out] < 0.8 * speed[k_in]
    assert 13 < ang["angle_of_attack"][k_out] < 17
    assert len(shot.coils) == 30 and shot.sample_rate == pytest.approx(1e5)
    assert shot.n_samples >= 2000
    # pre-trigger: the record starts with the projectile far from every coil
    far = np.min(np.linalg.norm(x[0, :3] - shot.coils.position, axis=1))
    assert far > 3.0


def test_tumbling_turns_ninety_degrees():
    x = small_shot("tumbling").truth
    u = x[:, 6:9] / np.linalg.norm(x[:, 6:9], axis=1, keepdims=True)
    assert np.degrees(np.arccos(np.clip(u[0] @ u[-1], -1, 1))) == pytest.approx(90, abs=1)


@pytest.mark.parametrize("name", SCENARIOS)
@pytest.mark.parametrize("layout", LAYOUTS)
def test_every_scenario_and_layout_passes_the_contract_check(tmp_path, checker, name, layout):
    sc = load_scenario(name)
    shot = simulate(sc, load_layout(layout), noise=0.001)
    path = tmp_path / "shot.h5"
    write_shot(shot, path)
    out = checker(path, physics=True)
    assert out.returncode == 0, out.stdout
    std = float(out.stdout.split("std ")[1].split(",")[0])
    assert 0.0009 < std < 0.0011


def test_shot_roundtrip_and_atomic_replace(tmp_path):
    shot = small_shot("straight_yaw", rate=2e4)
    path = tmp_path / "s.h5"
    write_shot(shot, path)
    back = read_shot(path)
    assert np.array_equal(back.voltage, shot.voltage) and np.array_equal(back.truth, shot.truth)
    assert back.coils.name == shot.coils.name and back.nose_sign == 1.0
    before = path.read_bytes()
    bad = dataclasses.replace(shot, voltage=shot.voltage[:, :3])
    with pytest.raises(ValueError):
        write_shot(bad, path)
    assert path.read_bytes() == before
    assert not list(tmp_path.glob(".*.part"))


def test_interrupted_write_leaves_nothing(tmp_path):
    from magfilter.io import atomic_h5

    with pytest.raises(KeyboardInterrupt), atomic_h5(tmp_path / "t.h5") as f:
        f["x"] = np.zeros(3)
        raise KeyboardInterrupt
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("damage,field", [
    (lambda f: f.attrs.__setitem__("format", "other"), "attr format"),
    (lambda f: f.__delitem__("coils"), "coils"),
    (lambda f: (f.__delitem__("time"), f.create_dataset("time", data=np.zeros(5))), "time"),
    (lambda f: (f.__delitem__("voltage"), f.create_dataset("voltage", data=np.zeros((10, 3)))), "voltage"),
    (lambda f: f["time"].__setitem__(3, np.nan), "time"),
    (lambda f: f["coils/axis"].__setitem__(0, [2.0, 0, 0]), "coils/axis"),
])
def test_bad_shot_files_name_the_field(tmp_path, damage, field):
    shot = small_shot("straight_yaw", rate=2e4)
    path = tmp_path / "s.h5"
    write_shot(shot, path)
    with h5py.File(path, "r+") as f:
        damage(f)
    with pytest.raises(MagfilterError) as e:
        read_shot(path)
    assert e.value.field.startswith(field) and str(path) in str(e.value)


def test_angles_match_the_contract_checker_definitions():
    import importlib.util

    from conftest import CHECKER

    if not CHECKER.exists():
        pytest.skip("../shared is absent")
    spec = importlib.util.spec_from_file_location("check_files", CHECKER)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    x = small_shot("complex_manoeuvre", rate=2e3).truth
    for sign in (1.0, -1.0):
        ours, ref = derived_angles(x, sign), mod.angles(x, sign)
        for k in ours:
            assert np.max(np.abs(wrap(ours[k] - ref[k]))) < 1e-9


def test_angle_std_against_monte_carlo():
    rng = np.random.default_rng(3)
    x = np.array([0.1, 0.02, -0.01, 700.0, 20.0, -35.0, 1.8, 0.3, -0.2, 50.0, 80.0, -20.0])
    a = rng.normal(size=(12, 12)) * 0.1
    cov = a @ a.T * np.outer(np.r_[[1e-3] * 3, [5.0] * 3, [0.01] * 3, [10.0] * 3],
                             np.r_[[1e-3] * 3, [5.0] * 3, [0.01] * 3, [10.0] * 3])
    samples = rng.multivariate_normal(x, cov, size=100000)
    mc = derived_angles(samples)
    lin = angle_std(x[None], cov[None])
    ref = derived_angles(x[None])
    for k in mc:
        std_mc = np.std(wrap(mc[k] - ref[k][0]))
        assert lin[k][0] == pytest.approx(std_mc, rel=0.03), k


def test_track_roundtrip_and_events(tmp_path, checker):
    shot = small_shot("sand_target")
    n = shot.n_samples
    cov = np.tile(np.diag(np.r_[[1e-8] * 3, [1.0] * 3, [1e-4] * 3, [1.0] * 3]), (n, 1, 1))
    tr = finish_track(Track(shot.time, shot.truth, cov, np.ones(n, bool), "truth", "s.h5"), 1.0,
                      {"entry": shot.entry_x, "exit": shot.exit_x})
    ev = tr.events["exit"]
    k = np.argmax(shot.truth[:, 0] >= shot.exit_x)
    assert shot.time[k - 1] <= ev["time"] <= shot.time[k]
    assert ev["angle_of_attack"] == pytest.approx(derived_angles(shot.truth[k:k + 1])["angle_of_attack"][0], abs=0.1)
    assert ev["time_std"] == pytest.approx(1e-4 / shot.truth[k, 3], rel=0.05)
    write_shot(shot, tmp_path / "s.h5")
    write_track(tr, tmp_path / "t.h5")
    assert checker(tmp_path / "s.h5", tmp_path / "t.h5").returncode == 0
    back = read_track(tmp_path / "t.h5")
    assert back.events["exit"]["time"] == ev["time"] and np.array_equal(back.state, tr.state)
