"""Corrupted shot files: magfilter reads them or raises its own clear error."""

import h5py
import numpy as np
from conftest import small_shot
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from magfilter.data import MagfilterError
from magfilter.io import read_shot, write_shot

DATASETS = ["time", "voltage", "coils/position", "coils/axis", "coils/turns", "coils/area", "coils/gain",
            "coils/sensor", "coils/name", "noise_std", "truth/state"]
ATTRS = ["format", "version", "nose_sign", "entry_x", "exit_x"]

_SHOT = small_shot("straight_yaw", noise=0.001, rate=2e3)

damage = st.lists(st.tuples(st.sampled_from(["remove", "reshape", "retype", "attr"]),
                            st.sampled_from(DATASETS + ATTRS), st.integers(0, 5)), min_size=1, max_size=4)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(damage)
def test_corrupted_files_read_or_raise_our_error(tmp_path, edits):
    path = tmp_path / "s.h5"
    write_shot(_SHOT, path)
    with h5py.File(path, "r+") as f:
        for op, name, k in edits:
            if name in ATTRS:
                if op == "remove" and name in f.attrs:
                    del f.attrs[name]
                elif op != "remove":
                    f.attrs[name] = ["text", -3.0, np.nan, 7, b"x", np.zeros(2)][k]
                continue
            if name not in f:
                continue
            data = f[name][()]
            del f[name]
            if op == "remove":
                continue
            if op == "reshape":
                a = np.asarray(data).ravel()
                new = a[: max(a.size - k - 1, 0)] if k % 2 else a.reshape(-1, 1) if a.size else a
            elif op == "retype":
                new = np.asarray(data).astype("S8") if k % 2 else np.asarray(data, dtype=object).astype(str).astype("S")
            else:
                new = np.full(np.shape(data), np.nan) if np.asarray(data).dtype.kind == "f" else data
            f.create_dataset(name, data=new)
    try:
        shot = read_shot(path)
    except MagfilterError as e:
        assert str(path) in str(e) and "\n" not in str(e)
    else:
        assert shot.voltage.shape == (shot.time.size, len(shot.coils))
