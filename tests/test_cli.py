"""The command line: the main job, and bad input refused in one line."""

import numpy as np
import pytest
from conftest import refused, run_cli, small_shot


@pytest.fixture(scope="module")
def shot_file(tmp_path_factory):
    d = tmp_path_factory.mktemp("cli")
    out = run_cli("simulate", "sand_target", "--out", d / "shot.h5", "--noise", "0.001", "--seed", "9")
    assert out.returncode == 0, out.stderr
    return d / "shot.h5"


def test_simulate_info_track_and_contract(shot_file, checker, tmp_path):
    info = run_cli("info", shot_file)
    assert info.returncode == 0 and "pre-trigger" in info.stdout and "truth        present" in info.stdout
    for method in ("ukf", "rts", "polynomial", "graph", "fixedlag"):
        out = run_cli("track", shot_file, "--method", method, "--out", tmp_path / f"{method}.h5", "--quiet")
        assert out.returncode == 0, out.stderr
        assert checker(shot_file, tmp_path / f"{method}.h5").returncode == 0
    told = {method: run_cli("info", tmp_path / f"{method}.h5").stdout for method in ("rts", "graph")}
    assert "exit at t =" in told["rts"] and "angle_of_attack" in told["rts"]
    for method in ("rts", "graph"):      # the smoothers' drag law (issue 14)
        assert "drag law" in told[method]


def test_simulate_with_another_layout(tmp_path, checker):
    out = run_cli("simulate", "tumbling", "--layout", "six", "--out", tmp_path / "s.h5")
    assert out.returncode == 0, out.stderr
    assert checker(tmp_path / "s.h5", physics=True).returncode == 0


def test_config_file_sets_the_model(shot_file, tmp_path):
    cfg = tmp_path / "c.toml"
    cfg.write_text("[model]\nq_accel = 2e5\nq_dipole = 3e9\n")
    out = run_cli("track", shot_file, "--method", "ukf", "--out", tmp_path / "t.h5", "--config", cfg, "--quiet")
    assert out.returncode == 0, out.stderr
    import h5py

    with h5py.File(tmp_path / "t.h5") as f:
        assert f.attrs["q_accel"] == 2e5 and f.attrs["q_dipole"] == 3e9


def test_bad_inputs_exit_2_with_one_line(tmp_path, shot_file):
    txt = tmp_path / "text.h5"
    txt.write_text("not hdf5")
    assert "not a readable HDF5" in refused("info", txt)
    trunc = tmp_path / "trunc.h5"
    trunc.write_bytes(shot_file.read_bytes()[:4000])
    assert "trunc.h5" in refused("track", trunc, "--method", "ukf", "--out", tmp_path / "o.h5")
    assert "does not exist" in refused("simulate", "sand_target", "--out", tmp_path / "no" / "s.h5")
    sc = tmp_path / "sc.toml"
    sc.write_text('sample_rate = -5\nduration = 0.01\n[trajectory]\nstart = [0,0,0]\nvelocity = [1,0,0]\n'
                  '[moment]\nmagnitude = 1\n')
    assert "sample_rate" in refused("simulate", sc, "--out", tmp_path / "s.h5")
    sc.write_text('sample_rate = 5e4\nduration = 0.01\nspeed = 3\n[trajectory]\nstart = [0,0,0]\n'
                  'velocity = [1,0,0]\n[moment]\nmagnitude = 1\n')
    assert "speed: unknown key" in refused("simulate", sc, "--out", tmp_path / "s.h5")
    cfg = tmp_path / "c.toml"
    cfg.write_text("[model]\nq_acel = 1\n")
    assert "q_acel" in refused("track", shot_file, "--method", "ukf", "--out", tmp_path / "o.h5",
                            "--config", cfg)
    assert not (tmp_path / "o.h5").exists() and not (tmp_path / "s.h5").exists()
    assert not list(tmp_path.glob(".*.part"))


def test_existing_output_is_replaced_only_when_complete(tmp_path, shot_file):
    out = tmp_path / "t.h5"
    out.write_bytes(b"old")
    cfg = tmp_path / "c.toml"
    cfg.write_text("[model]\nq_accel = -1\n")
    refused("track", shot_file, "--method", "ukf", "--out", out, "--config", cfg)
    assert out.read_bytes() == b"old"


def test_demo_runs_the_main_job(tmp_path):
    out = run_cli("demo", "--out", tmp_path / "demo", "--quiet")
    assert out.returncode == 0, out.stderr
    for f in ("shot.h5", "track_rts.h5", "voltages.png", "tracks.png", "summary.md", "report/report.html",
              "report/positions.png", "report/angles.png", "report/errors.png", "report/residuals.png"):
        assert (tmp_path / "demo" / f).exists()
    table = (tmp_path / "demo" / "summary.md").read_text()
    rmse = {row.split("|")[1].strip(): float(row.split("|")[3]) for row in table.splitlines()[2:]}
    assert rmse["rts"] < rmse["ukf"] < rmse["pointwise"]
    assert np.isfinite(list(rmse.values())).all()


def _rewrite(path, name, data):
    import h5py

    with h5py.File(path, "a") as f:
        if name in f:
            del f[name]
        if data is not None:
            f[name] = data


BROKEN = {
    "extra voltage column": (lambda v, t: ("voltage", np.hstack([v, v[:, :1]])), "voltage: has 31 channels"),
    "time not increasing": (lambda v, t: ("time", np.r_[t[:10], t[9], t[11:]]), "time: is not strictly increasing"),
    "NaN in time": (lambda v, t: ("time", np.where(np.arange(t.size) == 7, np.nan, t)), "time: has non-finite"),
    "no coils group": (lambda v, t: ("coils", None), "coils: missing"),
    "zero-length voltage": (lambda v, t: ("voltage", np.zeros((0, v.shape[1]))), "voltage: has 0 samples"),
}


@pytest.mark.parametrize("case", sorted(BROKEN))
def test_broken_shot_files_exit_2_naming_file_and_field(case, shot_file, tmp_path):
    import h5py

    bad = tmp_path / "broken.h5"
    bad.write_bytes(shot_file.read_bytes())
    with h5py.File(bad) as f:
        v, t = f["voltage"][()], f["time"][()]
    make, expect = BROKEN[case]
    _rewrite(bad, *make(v, t))
    for args in (("info", bad), ("track", bad, "--method", "ukf", "--out", tmp_path / "o.h5")):
        line = refused(*args)
        assert "broken.h5" in line and expect in line, line
    assert not (tmp_path / "o.h5").exists() and not list(tmp_path.glob(".*.part"))


def test_input_is_never_opened_for_writing(shot_file, tmp_path):
    import hashlib
    import os
    import stat

    ro = tmp_path / "ro.h5"
    ro.write_bytes(shot_file.read_bytes())
    os.chmod(ro, stat.S_IRUSR | stat.S_IRGRP)
    before = hashlib.sha256(ro.read_bytes()).hexdigest()
    out = run_cli("track", ro, "--method", "ukf", "--out", tmp_path / "t.h5", "--quiet")
    assert out.returncode == 0, out.stderr
    assert hashlib.sha256(ro.read_bytes()).hexdigest() == before
    assert "is the input" in refused("track", ro, "--method", "ukf", "--out", ro)


def test_interrupted_track_leaves_no_file(tmp_path):
    import signal
    import subprocess
    import sys
    import time

    from magfilter.io import write_shot

    # its own shot at 100 kHz: a pointwise fit of several seconds, so that the signal surely comes
    # during it (on the shared 20 kHz shot the fit could end first: flaky in the session-9 suite)
    shot_file = tmp_path / "long.h5"
    write_shot(small_shot("straight_yaw", noise=0.001, rate=1e5, seed=1), shot_file)
    old = tmp_path / "t.h5"
    old.write_bytes(b"previous result")
    proc = subprocess.Popen([sys.executable, "-m", "magfilter", "-v", "track", str(shot_file), "--method", "pointwise",
                             "--out", str(old)], stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    seen = ""
    while time.time() < deadline and "pointwise fit" not in seen:   # wait for the pool (the -v log)
        seen += proc.stderr.read(1)
    assert "pointwise fit" in seen, seen
    # then at once when a pool worker is up (a fixed 1 s wait came after the
    # fit, 0.85 s, once the suite ran with one BLAS thread per process)
    while time.time() < deadline and not subprocess.run(["ps", "-o", "pid=", "--ppid", str(proc.pid)],
                                                        capture_output=True, text=True).stdout.split():
        time.sleep(0.02)
    proc.send_signal(signal.SIGINT)
    err = proc.communicate(timeout=120)[1]
    assert proc.returncode == 130, (proc.returncode, err)
    assert "interrupted; no output written" in err and "Traceback" not in err, err
    assert old.read_bytes() == b"previous result"
    assert not list(tmp_path.glob(".*.part"))
