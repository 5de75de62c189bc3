"""Oscilloscope records in: LeCroy .trc, Tektronix .isf, Keysight .bin and
Rigol DS1000E .wfm files written to their documented layouts (tests/scope_files.py) become one
shot with the time base and volts the files state; mismatched time bases are
refused in one line."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from conftest import refused, run_cli
from scope_files import write_isf, write_keysight_bin, write_rigol_1000e_wfm, write_trc

pytest.importorskip("RigolWFM")

from magfilter.io import read_shot
from magfilter.scopes import read_scope

F32 = np.float32
N, DT, T0 = 600, 1e-5, -2e-3

def layout_text(name: str, records: list[str]) -> str:
    """A layout of one three-axis sensor whose channels are ``records``."""
    text = f'name = "{name}"\n[coil]\nturns = 500\narea = 2.0e-4\n'
    for label, rec, axis in zip("abc", records, ("1, 0, 0", "0, 1, 0", "0, 0, 1")):
        text += (f'[[channel]]\nname = "{label}"\nrecord = "{rec}"\nposition = [0.0, 0.3, 0.0]\n'
                 f"axis = [{axis}]\n")
    return text


LAYOUT = layout_text("scopes", ["C1Trace00000", "tek7", "scope2:CH2"])


def records(tmp_path: Path, tek_t0: float = T0, tek_dt: float = DT, tek_n: int = N, unit: str = "V"):
    rng = np.random.default_rng(3)
    adc = rng.integers(-20000, 20000, (3, max(N, tek_n)))
    ks = rng.normal(0, 0.01, (2, N)).astype(F32)
    write_trc(tmp_path / "C1Trace00000.trc", adc[0, :N], 2.5e-6, -1e-3, DT, T0, source=0, vert_unit=unit)
    write_isf(tmp_path / "tek7.isf", adc[1, :tek_n], 4e-7, 12.0, 5e-4, tek_dt, tek_t0 + 3 * tek_dt, 3, "Ch4")
    write_keysight_bin(tmp_path / "scope2.bin", [(ks[0], DT, T0, "1"), (ks[1], DT, T0, "2")])
    (tmp_path / "lab.toml").write_text(LAYOUT)
    files = [tmp_path / n for n in ("C1Trace00000.trc", "tek7.isf", "scope2.bin")]
    return files, tmp_path / "lab.toml", adc, ks


def test_each_format_reads_its_documented_time_base_and_calibration(tmp_path):
    files, _, adc, ks = records(tmp_path)
    (c,) = read_scope(files[0])
    assert (c.name, c.unit, c.t0, c.dt) == ("CH1", "V", T0, float(F32(DT)))
    np.testing.assert_array_equal(c.volts, float(F32(2.5e-6)) * adc[0, :N] - float(F32(-1e-3)))
    (c,) = read_scope(files[1])
    assert (c.name, c.unit, c.dt) == ("CH4", "V", DT)
    assert c.t0 == pytest.approx(T0, abs=1e-18)
    np.testing.assert_array_equal(c.volts, 5e-4 + 4e-7 * (adc[1, :N] - 12.0))
    k1, k2 = read_scope(files[2])
    assert (k1.name, k2.name, k2.t0, k2.dt, k2.unit) == ("CH1", "CH2", T0, DT, "V")
    np.testing.assert_array_equal(k2.volts, ks[1].astype(float))


def test_isf_curve_is_its_block_length(tmp_path):
    """A sample whose low byte is a newline stays (the block header gives the length)."""
    adc = np.array([1, 2, 3, 0x010A, 0x0A0A])
    write_isf(tmp_path / "t.isf", adc, 1e-3, 0.0, 0.0, 1e-6, 0.0)
    (c,) = read_scope(tmp_path / "t.isf")
    np.testing.assert_array_equal(c.volts, 1e-3 * adc)


def test_three_records_make_one_shot(tmp_path):
    files, layout, adc, ks = records(tmp_path)
    out = run_cli("import", *files, "--layout", layout, "--out", tmp_path / "shot.h5")
    assert out.returncode == 0, out.stderr
    assert "scope2:CH1" in out.stderr          # the unused channel is named
    shot = read_shot(tmp_path / "shot.h5")
    np.testing.assert_allclose(shot.time, T0 + float(F32(DT)) * np.arange(N), rtol=0, atol=1e-15)
    np.testing.assert_array_equal(shot.voltage[:, 0], float(F32(2.5e-6)) * adc[0, :N] - float(F32(-1e-3)))
    np.testing.assert_array_equal(shot.voltage[:, 1], 5e-4 + 4e-7 * (adc[1, :N] - 12.0))
    np.testing.assert_array_equal(shot.voltage[:, 2], ks[1].astype(float))
    assert "trigger offsets aligned" in shot.attrs["auto_scope_timebase"]


def test_offsets_a_whole_number_of_samples_apart_are_cut_to_the_common_span(tmp_path):
    files, layout, adc, _ = records(tmp_path, tek_t0=T0 - 5 * DT, tek_n=N + 5)
    out = run_cli("import", *files, "--layout", layout, "--out", tmp_path / "shot.h5")
    assert out.returncode == 0, out.stderr
    shot = read_shot(tmp_path / "shot.h5")
    assert shot.n_samples == N
    np.testing.assert_array_equal(shot.voltage[:, 1], 5e-4 + 4e-7 * (adc[1, 5:N + 5] - 12.0))
    assert "cut to the common span" in shot.attrs["auto_scope_timebase"]


@pytest.mark.parametrize("kw, what", [({"tek_t0": T0 + 0.4 * DT}, "not aligned to a sample"),
                                      ({"tek_dt": 1.001 * DT}, "sample interval"),
                                      ({"unit": "A"}, "unknown unit")])
def test_mismatched_records_are_refused(tmp_path, kw, what):
    files, layout, _, _ = records(tmp_path, **kw)
    line = refused("import", *files, "--layout", layout, "--out", tmp_path / "shot.h5")
    assert what in line
    assert not (tmp_path / "shot.h5").exists()


def test_layout_channel_missing_from_the_records_is_refused(tmp_path):
    files, layout, _, _ = records(tmp_path)
    line = refused("import", *files[:2], "--layout", layout, "--out", tmp_path / "shot.h5")
    assert "scope2:CH2" in line


def test_one_record_through_import_record(tmp_path):
    from magfilter.importers import import_record

    files, _, adc, _ = records(tmp_path)
    (tmp_path / "one.toml").write_text(LAYOUT.split("[[channel]]")[0] + "[[channel]]" + LAYOUT.split("[[channel]]")[1])
    shot = import_record(files[0], tmp_path / "one.toml")
    np.testing.assert_array_equal(shot.voltage[:, 0], float(F32(2.5e-6)) * adc[0, :N] - float(F32(-1e-3)))


RIGOL_LAYOUT = layout_text("rigol", ["ds1102e:CH1", "ds1102e:CH2", "ds1052e:CH1"])


def rigol_records(tmp_path: Path):
    """A two-channel DS1000E record (10x probe on channel 2) and a one-channel
    one (channel 2 off), 100 kHz, trigger offset 2 us: each channel's volts
    and the first sample's time as the file states them."""
    rng = np.random.default_rng(11)
    raw = rng.integers(0, 256, (3, N)).astype(np.uint8)
    rate = 1e5
    write_rigol_1000e_wfm(tmp_path / "ds1102e.wfm", [raw[0], raw[1]], [500_000, 2_000_000], [-30, 12], [1.0, 10.0],
                          rate, 2_000_000)
    write_rigol_1000e_wfm(tmp_path / "ds1052e.wfm", [raw[2], None], [100_000, 100_000], [7, 0], [1.0, 1.0], rate,
                          2_000_000)
    (tmp_path / "rigol.toml").write_text(RIGOL_LAYOUT)

    def volts(raw_i, scale_uv, shift, probe):
        per_count = 1e-6 * scale_uv * float(F32(probe)) / 25.0    # a division is 25 counts
        return per_count * (125.0 - raw_i.astype(float)) - shift * per_count

    dt = 1.0 / float(F32(rate))
    t0 = 1e-12 * 2_000_000 - N * dt / 2            # the trigger offset is the record's middle
    expect = [volts(raw[0], 500_000, -30, 1.0), volts(raw[1], 2_000_000, 12, 10.0), volts(raw[2], 100_000, 7, 1.0)]
    return [tmp_path / "ds1102e.wfm", tmp_path / "ds1052e.wfm"], tmp_path / "rigol.toml", expect, t0, dt


def test_rigol_wfm_reads_its_documented_time_base_and_calibration(tmp_path):
    files, _, expect, t0, dt = rigol_records(tmp_path)
    c1, c2 = read_scope(files[0])
    assert (c1.name, c2.name, c1.unit, c2.unit) == ("CH1", "CH2", "V", "V")
    assert c1.t0 == c2.t0 == t0 and c1.dt == pytest.approx(dt, rel=1e-12) and c2.dt == pytest.approx(dt, rel=1e-12)
    np.testing.assert_array_equal(c1.volts, expect[0])
    np.testing.assert_array_equal(c2.volts, expect[1])
    (c,) = read_scope(files[1])                                   # channel 2 off: not in the record
    assert c.name == "CH1" and c.t0 == t0
    np.testing.assert_array_equal(c.volts, expect[2])


def test_rigol_wfm_records_make_one_shot(tmp_path):
    files, layout, expect, t0, dt = rigol_records(tmp_path)
    out = run_cli("import", *files, "--layout", layout, "--out", tmp_path / "shot.h5")
    assert out.returncode == 0, out.stderr
    shot = read_shot(tmp_path / "shot.h5")
    assert shot.n_samples == N
    np.testing.assert_allclose(shot.time, t0 + dt * np.arange(N), rtol=0, atol=1e-15)
    for j in range(3):
        np.testing.assert_array_equal(shot.voltage[:, j], expect[j])
    assert "trigger offsets aligned" in shot.attrs["auto_scope_timebase"]


SAMPLES = os.environ.get("MAGFILTER_SCOPE_SAMPLES")


@pytest.mark.skipif(not SAMPLES or not Path(SAMPLES).is_dir(),
                    reason="set MAGFILTER_SCOPE_SAMPLES to RigolWFM's sdist tests/files folder")
def test_instrument_written_samples_agree_with_the_reader():
    """Every LeCroy and Keysight sample file of the reader's source
    distribution: same time axis as RigolWFM, volts within its float32 rounding."""
    import RigolWFM.wfm as wfm

    files = sorted(Path(SAMPLES).rglob("*.trc")) + sorted(Path(SAMPLES).rglob("agilent*.bin"))
    assert files
    from magfilter.data import MagfilterError

    for f in files:
        try:
            theirs = wfm.Wfm.from_file(str(f)).channels
        except Exception:              # a sample the reader itself cannot read: refused in one line
            with pytest.raises(MagfilterError):
                read_scope(f)
            continue
        ours = read_scope(f)
        assert len(ours) == len(theirs)
        for a, b in zip(ours, theirs):
            t = a.t0 + a.dt * np.arange(a.volts.size)
            np.testing.assert_allclose(t, b.times, rtol=0, atol=1e-6 * a.dt + 1e-9 * abs(a.t0))
            np.testing.assert_allclose(a.volts, b.volts, rtol=2 ** -23, atol=1e-12)


def test_tektronix_wfm_written_by_tektronix_library(tmp_path):
    """A WFM#003 file written by tm_data_types (Tektronix's own library)
    joins a LeCroy record in one shot, volts exactly raw * spacing + offset."""
    tm = pytest.importorskip("tm_data_types")
    rng = np.random.default_rng(5)
    raw = rng.integers(-20000, 20000, N).astype(np.int16)
    w = tm.AnalogWaveform()
    w.y_axis_values, w.y_axis_spacing, w.y_axis_offset = raw, 2.5e-6, 1e-3
    w.x_axis_spacing, w.trigger_index = DT, -T0 / DT
    tm.write_file(str(tmp_path / "tek7.wfm"), w)
    files, _, _, _ = records(tmp_path)
    (tmp_path / "two.toml").write_text(LAYOUT.rsplit("[[channel]]", 1)[0])
    out = run_cli("import", files[0], tmp_path / "tek7.wfm", "--layout", tmp_path / "two.toml",
                  "--out", tmp_path / "shot.h5")
    assert out.returncode == 0, out.stderr
    shot = read_shot(tmp_path / "shot.h5")
    np.testing.assert_array_equal(shot.voltage[:, 1], raw * 2.5e-6 + 1e-3)
    assert shot.n_samples == N and shot.time[0] == pytest.approx(T0, abs=1e-15)
