"""The shot report: figures and one self-contained HTML page with the
entry/exit table for every method side by side."""

import re

import numpy as np
import pytest
from conftest import run_cli, small_shot

from magfilter.estimators import run_method
from magfilter.io import write_shot, write_track
from magfilter.report import event_table


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("report")
    shot = small_shot("sand_target", noise=0.001, seed=5)
    write_shot(shot, d / "shot.h5")
    tracks = {}
    for m in ("ukf", "rts"):
        tracks[m] = run_method(shot, m)
        write_track(tracks[m], d / f"{m}.h5")
    return d, shot, tracks


def test_report_command_writes_figures_and_one_page(files):
    d, shot, tracks = files
    out = run_cli("report", d / "shot.h5", d / "ukf.h5", d / "rts.h5", "--out", d / "rep")
    assert out.returncode == 0, out.stderr
    page = (d / "rep" / "report.html").read_text()
    for png in ("positions", "angles", "errors", "deceleration", "residuals"):
        assert (d / "rep" / f"{png}.png").stat().st_size > 20_000
    assert page.count('src="data:image/png;base64,') == 5 and "<img" in page and 'src="http' not in page
    # the drag-law table: the scenario's truth and the smoother's 95 % interval
    m = tracks["rts"].mechanics
    assert "Drag law inside the target" in page and "<td>c2 (1/m)</td><td>0.47</td>" in page
    assert f"{m['c2']:.5g} &plusmn; {1.96 * m['c2_std']:.3g}" in page
    head = re.search(r"<tr><th>event</th>(.*?)</tr>", page).group(1)
    assert "<th>truth</th><th>ukf</th><th>rts</th>" in head
    for ev in ("entry", "exit"):
        for q in ("time (ms)", "angle of attack (deg)", "obliquity (deg)", "pitch (deg)", "yaw (deg)"):
            assert f"<td>{ev}</td><td>{q}</td>" in page
    # the table shows each track's own event values and 95 % half-widths
    e = tracks["rts"].events["entry"]
    assert f"{e['angle_of_attack']:.3f} &plusmn; {1.96 * e['angle_of_attack_std']:.3f}" in page


def test_event_table_holds_truth_and_every_method(files):
    d, shot, tracks = files
    rows = event_table(shot, list(tracks.values()))
    assert len(rows) == 2 * 7
    for r in rows:
        assert r["truth"] is not None and np.isfinite(r["truth"])
        for m in tracks:
            val, half = r[m]
            assert np.isfinite(val) and half > 0
    aoa = next(r for r in rows if r["event"] == "exit" and r["quantity"] == "angle_of_attack")
    assert abs(aoa["rts"][0] - aoa["truth"]) < 3 * aoa["rts"][1]


def test_report_refuses_a_track_of_another_shot(files, tmp_path):
    d, shot, tracks = files
    other = small_shot("straight_yaw", noise=0.001, rate=2e4)
    write_track(run_method(other, "ukf"), tmp_path / "other.h5")
    out = run_cli("report", d / "shot.h5", tmp_path / "other.h5", "--out", tmp_path / "rep")
    assert out.returncode == 2 and "other.h5" in out.stderr and "time axis" in out.stderr
    assert not (tmp_path / "rep").exists()


def test_describe_mechanics_says_a_bounded_law():
    """A law fitted again with c0, c2 >= 0 (mechanics.drag_law's physical-law
    rule) is a fit, with its values, and ``magfilter info`` (and the report's
    track text) says it was bounded; a plain "ok" fit adds no status line."""
    from magfilter.data import Track
    from magfilter.report import describe_mechanics

    n = 4
    bounded = ("ok (with c0, c2 >= 0: c0 at its bound (0); the free fit's c0 = -2.598e+04 +- 4.3e+03, "
               "c2 = 0.5396 +- 0.012 is not physical)")
    law = {"model": "poncelet", "fit_status": bounded, "c0": 0.0, "c0_std": 3.0e3, "c2": 0.52, "c2_std": 0.01,
           "c0_c2_corr": -0.9, "entry_speed": 700.0, "entry_speed_std": 2.0, "samples": 40, "chi2_dof": 1.1,
           "stopped_inside": 0, "exit_speed": 400.0, "exit_speed_std": 1.0}
    tr = Track(time=np.arange(n) * 1e-5, state=np.zeros((n, 12)), covariance=np.broadcast_to(np.eye(12), (n, 12, 12)),
               valid=np.ones(n, bool), method="rts", mechanics=law)
    lines = [ln.strip() for ln in describe_mechanics(tr)]
    assert f"the law's fit: {bounded}" in lines, lines
    assert any(ln.startswith("c2 ") for ln in lines) and not any("no c0, c2" in ln for ln in lines), lines
    tr.mechanics = dict(law, fit_status="ok")
    assert not any("the law's fit" in ln for ln in describe_mechanics(tr))
