"""Exports: CSV and CF-trajectory netCDF that round-trip through xarray,
Track.to_xarray(), ``magfilter info --json``; the interactive HTML report
rendered in headless Chromium without script errors."""

from __future__ import annotations

import csv
import json
import os
import shutil
import subprocess

import numpy as np
import pytest
from conftest import refused, run_cli, small_shot

from magfilter.config import load_config
from magfilter.data import ANGLE_NAMES, STATE_NAMES
from magfilter.estimators.ukf import track
from magfilter.io import read_track, write_shot, write_track


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("export")
    shot = small_shot("straight_yaw", noise=0.01, seed=2, rate=50e3)
    tr = track(shot, load_config())
    tr.info["auto_test_decision"] = "from the data"
    write_shot(shot, d / "shot.h5")
    write_track(tr, d / "track.h5")
    return d, shot, read_track(d / "track.h5")


def test_csv_has_every_sample_with_units(files):
    d, _, tr = files
    out = run_cli("export", d / "track.h5", "--to", "csv", "--out", d / "t.csv")
    assert out.returncode == 0, out.stderr
    with open(d / "t.csv") as fh:
        rows = list(csv.reader(fh))
    head = rows[0]
    assert head[:3] == ["time [s]", "valid [1]", "px [m]"] and "mdz_std [A m2 s-1]" in head
    assert len(rows) - 1 == tr.time.size
    col = {h.split(" [")[0]: j for j, h in enumerate(head)}
    k = int(np.flatnonzero(tr.valid)[5])
    assert float(rows[k + 1][col["vx"]]) == tr.state[k, 3]
    assert float(rows[k + 1][col["vx_std"]]) == np.sqrt(tr.covariance[k, 3, 3])
    assert float(rows[k + 1][col["yaw"]]) == tr.angles["yaw"][k]


def test_netcdf_is_a_cf_trajectory_that_round_trips_through_xarray(files):
    xr = pytest.importorskip("xarray")
    pytest.importorskip("h5netcdf")
    d, _, tr = files
    out = run_cli("export", d / "track.h5", "--to", "netcdf", "--out", d / "t.nc")
    assert out.returncode == 0, out.stderr
    ds = xr.open_dataset(d / "t.nc", engine="h5netcdf")
    assert ds.attrs["featureType"] == "trajectory" and ds.attrs["Conventions"].startswith("CF-")
    assert ds["trajectory"].attrs["cf_role"] == "trajectory_id"
    assert ds["time"].attrs["standard_name"] == "time" and ds["time"].attrs["units"] == "s"
    assert all("units" in ds[nm].attrs for nm in STATE_NAMES + ANGLE_NAMES)
    np.testing.assert_array_equal(ds["time"].values, tr.time)
    for j, nm in enumerate(STATE_NAMES):
        np.testing.assert_array_equal(ds[nm].values, tr.state[:, j])
    np.testing.assert_array_equal(ds["covariance"].values, tr.covariance)
    np.testing.assert_array_equal(ds["valid"].values.astype(bool), tr.valid)
    assert ds.attrs["auto_test_decision"] == "from the data"
    xr.testing.assert_identical(ds.load(), tr.to_xarray())


def test_info_json(files):
    d, shot, tr = files
    out = run_cli("info", "--json", d / "shot.h5", d / "track.h5")
    assert out.returncode == 0, out.stderr
    s, t = json.loads(out.stdout)
    assert (s["kind"], s["samples"], s["channels"]) == ("shot", shot.n_samples, len(shot.coils))
    assert s["sample_rate_hz"] == pytest.approx(50e3)
    assert [h["name"] for h in s["channel_health"]] == list(shot.coils.name)
    assert all(h["noise_v"] > 0 and not h["dead"] for h in s["channel_health"])
    assert (t["kind"], t["method"], t["valid"]) == ("track", "ukf", int(tr.valid.sum()))
    assert t["attrs"]["auto_test_decision"] == "from the data"
    one = json.loads(run_cli("info", "--json", d / "track.h5").stdout)
    assert one == t


def test_export_refuses_a_shot_file(files):
    d, _, _ = files
    assert "magfilter-track" in refused("export", d / "shot.h5", "--to", "csv", "--out", d / "x.csv")
    assert not (d / "x.csv").exists()


CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


@pytest.mark.skipif(CHROMIUM is None, reason="needs Debian's chromium for the headless render")
def test_interactive_report_renders_in_headless_chromium(files):
    pytest.importorskip("plotly")
    d, _, _ = files
    out = run_cli("report", d / "shot.h5", d / "track.h5", "--out", d / "rep", "--interactive")
    assert out.returncode == 0, out.stderr
    page = d / "rep" / "report_interactive.html"
    assert "<script src=\"http" not in page.read_text()[:20000]          # self-contained
    res = subprocess.run([CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
                          "--no-first-run", "--disable-background-networking", "--disable-component-update",
                          "--disable-sync", f"--user-data-dir={d / 'chrome'}", "--enable-logging=stderr", "--v=0",
                          "--virtual-time-budget=20000", "--dump-dom", page.as_uri()],
                         capture_output=True, text=True, timeout=240, check=False, env={**os.environ, "HOME": str(d)})
    assert res.returncode == 0, res.stderr[-2000:]
    console = [ln for ln in res.stderr.splitlines() if "CONSOLE" in ln]
    assert not [ln for ln in console if "Uncaught" in ln or "Error" in ln], console
    dom = res.stdout
    assert 'class="main-svg"' in dom                           # plotly drew its figure
    # one band + one line per panel for the track, truth on the state panels, one line per coil
    assert dom.count('class="trace scatter') >= 2 * (6 + len(ANGLE_NAMES))
