"""Digitiser records in (CSV, TDMS, HDF5): round trips through the layout's
record mapping, and records that do not fit the layout refused in one line."""

from __future__ import annotations

import h5py
import numpy as np
import pytest
from conftest import refused, run_cli, small_shot

from magfilter.importers import import_record, write_csv
from magfilter.io import read_shot
from magfilter.layouts import load_layout
from magfilter.scenario import load_scenario, simulate

LAYOUT = """name = "lab"
description = "eight corner sensors wired to a DAQ with its own channel names"
[record]
units = "mV"
[coil]
turns = 500
area = 2.0e-4
"""


def lab_layout(tmp_path):
    """Eight corner sensors; record names ai0..ai23 in a scrambled order, one
    coil wired backwards, a gain of 2 on one sensor and per-coil gains on another."""
    rng = np.random.default_rng(0)
    order = rng.permutation(24)
    text = LAYOUT
    corners = [(x, y, z) for x in (-0.5, 0.5) for y in (-0.25, 0.25) for z in (-0.25, 0.25)]
    for i, p in enumerate(corners):
        names = ", ".join(f'"ai{order[3 * i + j]}"' for j in range(3))
        text += f"[[sensor]]\nposition = {list(p)}\nrecord = [{names}]\n"
        if i == 2:
            text += "polarity = [1, -1, 1]\n"
        if i == 4:
            text += "gain = 2.0\n"
        if i == 6:
            text += "gain = [5.0, 5.0, 2.5]   # one per coil\n"
    path = tmp_path / "lab.toml"
    path.write_text(text)
    return path


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    d = tmp_path_factory.mktemp("lab")
    layout = lab_layout(d)
    shot = simulate(load_scenario("straight_yaw"), load_layout(layout), noise=0.001, seed=2)
    shot.voltage[100:110, 5] = np.nan
    from magfilter.layouts import load_layout_record

    names = load_layout_record(layout)[1]
    return d, layout, shot, names


def _columns(shot, names, scale=1.0):
    cols = {n: shot.voltage[:, c] * scale for c, n in enumerate(names)}
    return dict(sorted(cols.items(), key=lambda kv: int(kv[0][2:] or 0)))   # the DAQ's own order


def _same(imported, shot):
    assert np.allclose(imported.time, shot.time, rtol=1e-12, atol=0)
    assert np.array_equal(np.isnan(imported.voltage), np.isnan(shot.voltage))
    ok = np.isfinite(shot.voltage)
    assert np.allclose(imported.voltage[ok], shot.voltage[ok], rtol=1e-12, atol=0)
    for field in ("position", "axis", "turns", "area", "gain"):
        assert np.array_equal(getattr(imported.coils, field), getattr(shot.coils, field))


def test_layout_gains_and_polarities(lab):
    _, layout, shot, _ = lab
    g = load_layout(layout).gain
    assert g[7] == -1 and np.all(g[12:15] == 2) and np.all(g[18:20] == 5) and g[20] == 2.5
    assert (g == 1).sum() == 17


def test_csv_round_trip_with_units_and_mapping(lab, tmp_path, checker):
    d, layout, shot, names = lab
    write_csv(tmp_path / "rec.csv", shot.time, _columns(shot, names, 1e3), units="mV")
    _same(import_record(tmp_path / "rec.csv", layout), shot)
    out = run_cli("import", tmp_path / "rec.csv", "--layout", layout, "--out", tmp_path / "shot.h5")
    assert out.returncode == 0, out.stderr
    _same(read_shot(tmp_path / "shot.h5"), shot)
    assert checker(tmp_path / "shot.h5").returncode == 0


def test_csv_units_from_the_option_or_the_layout(lab, tmp_path):
    d, layout, shot, names = lab
    cols = _columns(shot, names, 1e6)
    with open(tmp_path / "bare.csv", "w") as fh:   # no units in the header, time in ms
        fh.write("# exported by a scope\ntime;" + ";".join(cols) + "\n")
        for i, t in enumerate(shot.time):
            fh.write(f"{float(t) * 1e3!r};"
                     + ";".join("" if np.isnan(c[i]) else repr(float(c[i])) for c in cols.values()) + "\n")
    _same(import_record(tmp_path / "bare.csv", layout, units="uV", time_units="ms"), shot)
    wrong = import_record(tmp_path / "bare.csv", layout, time_units="ms")    # the layout's mV
    assert np.allclose(wrong.voltage[10], shot.voltage[10] * 1e3)


def test_tdms_round_trip(lab, tmp_path):
    from nptdms import ChannelObject, GroupObject, RootObject, TdmsWriter

    d, layout, shot, names = lab
    dt = float(shot.time[1] - shot.time[0])
    chans = [ChannelObject("PXI1Slot2", n, v * 1e3, properties={"wf_increment": dt, "wf_start_offset": 0.0,
                                                                  "unit_string": "mV"})
             for n, v in _columns(shot, names).items()]
    with TdmsWriter(tmp_path / "rec.tdms") as w:
        w.write_segment([RootObject({"name": "shot 7"}), GroupObject("PXI1Slot2"), *chans])
    got = import_record(tmp_path / "rec.tdms", layout)
    assert np.allclose(got.time, shot.time - shot.time[0], rtol=0, atol=1e-12)
    got.time = shot.time
    _same(got, shot)


@pytest.mark.parametrize("form", ["group", "table"])
def test_hdf5_round_trip(lab, tmp_path, form):
    d, layout, shot, names = lab
    cols = _columns(shot, names)
    with h5py.File(tmp_path / "rec.h5", "w") as f:
        f["acq/t"] = shot.time * 1e6
        f["acq/t"].attrs["units"] = "us"
        if form == "group":
            for n, v in cols.items():
                f[f"acq/ch/{n}"] = v
                f[f"acq/ch/{n}"].attrs["unit"] = "V"   # else the layout's mV would apply
        else:
            f["acq/table"] = np.column_stack(list(cols.values()))
            f["acq/table"].attrs["channels"] = list(cols)
            f["acq/table"].attrs["units"] = "V"
    ds = "acq/ch" if form == "group" else "acq/table"
    _same(import_record(tmp_path / "rec.h5", layout, voltage_dataset=ds, time_dataset="acq/t"), shot)


def test_records_that_do_not_fit_are_refused(lab, tmp_path):
    d, layout, shot, names = lab
    cols = _columns(shot, names)
    cols.pop("ai3")
    write_csv(tmp_path / "short.csv", shot.time, cols)
    line = refused("import", tmp_path / "short.csv", "--layout", layout, "--out", tmp_path / "o.h5")
    assert "short.csv" in line and "ai3" in line
    write_csv(tmp_path / "names.csv", shot.time, _columns(shot, [f"x{i}" for i in range(24)]))
    line = refused("import", tmp_path / "names.csv", "--layout", layout, "--out", tmp_path / "o.h5")
    assert "names.csv" in line and "no record channel" in line
    back = shot.time.copy()
    back[50] = back[49]
    write_csv(tmp_path / "time.csv", back, _columns(shot, names))
    assert "not strictly increasing" in refused("import", tmp_path / "time.csv", "--layout", layout,
                                             "--out", tmp_path / "o.h5")
    (tmp_path / "text.csv").write_text("time,ai0\n0.0,abc\n")
    assert "'abc' is not a number" in refused("import", tmp_path / "text.csv", "--layout", layout,
                                           "--out", tmp_path / "o.h5")
    write_csv(tmp_path / "ok.csv", shot.time, _columns(shot, names))
    assert "is the input" in refused("import", tmp_path / "ok.csv", "--layout", layout, "--out", tmp_path / "ok.csv")
    assert not (tmp_path / "o.h5").exists() and not list(tmp_path.glob(".*.part"))


def test_unused_record_channels_warn(lab, tmp_path):
    d, layout, shot, names = lab
    cols = _columns(shot, names)
    cols["trigger"] = np.zeros(shot.n_samples)
    write_csv(tmp_path / "extra.csv", shot.time, cols)
    with pytest.warns(UserWarning, match="trigger"):
        import_record(tmp_path / "extra.csv", layout)


def test_builtin_layout_imports_by_coil_name(tmp_path):
    shot = small_shot("sand_target", noise=0.001, seed=1)
    write_csv(tmp_path / "r.csv", shot.time, {n: shot.voltage[:, c] for c, n in enumerate(shot.coils.name)})
    got = import_record(tmp_path / "r.csv", "ten")
    assert np.allclose(got.voltage, shot.voltage, rtol=1e-12, atol=0)
