"""Hostile input, signals and silent wrong answers (issue 16): every case is
a correct result, exit 2 with one line naming the file and field, or a
result with a warning naming the cause; no traceback, hang or stray file.

Most cases run the command line in-process (fast); the signal cases run it
as a user does, in a fresh interpreter."""

from __future__ import annotations

import dataclasses
import multiprocessing
import os
import signal
import stat
import subprocess
import sys
import time
import warnings

import h5py
import numpy as np
import pytest
from conftest import small_shot

from magfilter import cli
from magfilter.data import MagfilterError
from magfilter.io import read_shot, read_track, write_shot, write_track


@pytest.fixture
def cli_run(capsys):
    """``magfilter ARGS`` in this process: (exit status, stdout, stderr lines)."""
    def run(*args):
        saved = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)}
        show = warnings.showwarning
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("always")
                code = cli.main([str(a) for a in args])
        finally:
            for s, h in saved.items():
                signal.signal(s, h)
            warnings.showwarning = show
        out, err = capsys.readouterr()
        return code, out, [ln for ln in err.splitlines() if ln.strip()]
    return run


@pytest.fixture
def refuse(cli_run):
    """Expect exit 2 and exactly one stderr line; returns it."""
    def run(*args):
        code, out, err = cli_run(*args)
        assert code == 2 and len(err) == 1 and "Traceback" not in err[0], (code, err)
        return err[0]
    return run


@pytest.fixture
def undetermined(cli_run):
    """Expect exit 0 (a valid shot is never refused), a warning line naming
    the cause, and a track with every sample invalid; returns the warning."""
    def run(*args):
        code, out, err = cli_run(*args)
        lines = [ln for ln in err if "every sample invalid" in ln]
        assert code == 0 and len(lines) == 1 and not any("Traceback" in ln for ln in err), (code, err)
        out_path = args[args.index("--out") + 1]
        assert not read_track(out_path).valid.any()
        return lines[0]
    return run


@pytest.fixture(scope="module")
def shot():
    return small_shot("straight_yaw", noise=0.001, rate=2e4, seed=1)


@pytest.fixture(scope="module")
def files(tmp_path_factory, shot):
    """A shot file and a (pointwise-free, quick) UKF track of it."""
    from magfilter.estimators import run_method

    d = tmp_path_factory.mktemp("hostile")
    write_shot(shot, d / "shot.h5")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        tr = run_method(shot, "ukf")
    write_track(tr, d / "track.h5")
    return d


def _copy(files, tmp_path, name="shot.h5"):
    dst = tmp_path / name
    dst.write_bytes((files / name).read_bytes())
    return dst


# --- 1. outputs: refused before the work, never replaced half-way ----------------------------------

def test_out_refusals_before_any_work(files, tmp_path, refuse):
    shot = _copy(files, tmp_path)
    sc = tmp_path / "sc.toml"
    sc.write_text(open(_scenario_path("straight_yaw")).read())
    before = sc.read_bytes()
    assert "is the input" in refuse("simulate", sc, "--out", sc)
    assert sc.read_bytes() == before
    builtin = _scenario_path("straight_yaw")
    assert "is the input" in refuse("simulate", "straight_yaw", "--out", builtin)     # by its built-in name
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    assert "not a regular file" in refuse("simulate", sc, "--out", fifo)
    assert stat.S_ISFIFO(os.stat(fifo).st_mode)
    assert "not a regular file" in refuse("track", shot, "--method", "ukf", "--out", "/dev/null")
    (tmp_path / "folder").mkdir()
    t0 = time.time()
    assert "existing folder" in refuse("track", shot, "--method", "pointwise", "--out", tmp_path / "folder")
    assert time.time() - t0 < 30          # refused before the fit, not after it
    assert "longer than the file system allows" in refuse("simulate", sc, "--out", tmp_path / ("a" * 300 + ".h5"))
    cfg = tmp_path / "c.toml"
    cfg.write_text("[model]\nq_accel = 1e6\n")
    assert "is the input" in refuse("track", shot, "--method", "ukf", "--out", cfg, "--config", cfg)
    os.link(shot, tmp_path / "hard.h5")
    assert "is the input" in refuse("track", shot, "--method", "ukf", "--out", tmp_path / "hard.h5")
    assert not list(tmp_path.glob(".*.part"))


def _scenario_path(name):
    from magfilter.config import resolve

    return resolve(name, "scenarios")


def test_no_shot_written_that_the_reader_refuses(shot, tmp_path):
    bad = dataclasses.replace(shot, voltage=shot.voltage.copy())
    bad.voltage[3, 2] = np.inf
    with pytest.raises(MagfilterError, match="voltage: would have infinite values"):
        write_shot(bad, tmp_path / "s.h5")
    assert list(tmp_path.iterdir()) == []


def test_long_but_legal_name_is_written(tmp_path, cli_run):
    sc = tmp_path / "sc.toml"
    sc.write_text(open(_scenario_path("straight_yaw")).read().replace("sample_rate = ", "sample_rate = 1e4 #"))
    out = tmp_path / ("b" * 250 + ".h5")       # fits, but not with ".NAME.XXXXXXXX.part"
    code, _, err = cli_run("simulate", sc, "--out", out)
    assert code == 0, err
    assert read_shot(out).n_samples > 10 and not list(tmp_path.glob(".*.part"))


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_read_only_folder_refused(files, tmp_path, refuse):
    ro = tmp_path / "ro"
    ro.mkdir()
    os.chmod(ro, 0o555)
    try:
        assert "cannot write in folder" in refuse("track", files / "shot.h5", "--method", "ukf",
                                                  "--out", ro / "t.h5")
    finally:
        os.chmod(ro, 0o755)


def test_full_disk_leaves_nothing(files, tmp_path):
    """A write that fails half-way (here: the file-size limit, as a full disk
    would) is one line, exit 2, the old file intact, no temporary left."""
    import resource

    old = tmp_path / "t.h5"
    old.write_bytes(b"previous")

    def limit():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (20000, 20000))

    out = subprocess.run([sys.executable, "-m", "magfilter", "track", str(files / "shot.h5"), "--method", "ukf",
                          "--out", str(old), "--quiet"], capture_output=True, text=True, preexec_fn=limit,
                         timeout=600)
    lines = [ln for ln in out.stderr.splitlines() if ln.strip()]
    assert out.returncode == 2 and len(lines) == 1 and "cannot be written" in lines[0], out.stderr
    assert old.read_bytes() == b"previous" and not list(tmp_path.glob(".*.part"))


def test_report_folder_swapped_whole(files, tmp_path, cli_run, refuse, monkeypatch):
    rep = tmp_path / "rep"
    code, _, err = cli_run("report", files / "shot.h5", files / "track.h5", "--out", rep)
    assert code == 0, err
    first = {p.name: p.read_bytes() for p in rep.iterdir()}
    assert "report.html" in first

    from magfilter import plots

    def broken(*a, **k):
        raise MagfilterError("angles.png", "", "failed half-way")

    monkeypatch.setattr(plots, "plot_angles", broken)      # after positions.png is written
    assert "failed half-way" in refuse("report", files / "shot.h5", files / "track.h5", "--out", rep)
    assert {p.name: p.read_bytes() for p in rep.iterdir()} == first
    assert [p.name for p in tmp_path.iterdir()] == ["rep"]
    monkeypatch.undo()
    (rep / "stale.png").write_bytes(b"from an older report")
    code, _, err = cli_run("report", files / "shot.h5", files / "track.h5", "--out", rep)
    assert code == 0, err
    assert sorted(p.name for p in rep.iterdir()) == sorted(first)        # swapped whole: no stale figure
    assert [p.name for p in tmp_path.iterdir()] == ["rep"]
    # a folder holding other files, or the inputs, is never swapped away
    (rep / "notes.txt").write_text("mine")
    assert "other files" in refuse("report", files / "shot.h5", files / "track.h5", "--out", rep)
    assert "contains the input" in refuse("report", files / "shot.h5", files / "track.h5", "--out", files)


def test_mathtext_in_names_reaches_no_parser(files, tmp_path, cli_run):
    odd = tmp_path / "$\\frac{1}{$.h5"
    odd.write_bytes((files / "shot.h5").read_bytes())
    with h5py.File(odd, "a") as f:
        del f["coils/name"]
        f["coils/name"] = np.array([f"$\\bad{{{i}" for i in range(24)], dtype=h5py.string_dtype())
    code, _, err = cli_run("report", odd, files / "track.h5", "--out", tmp_path / "r")
    assert code == 0, err
    assert (tmp_path / "r" / "report.html").exists()


# --- signals: SIGINT and SIGTERM, pool workers included -------------------------------------------------

def _children(pid):
    try:
        out = subprocess.run(["ps", "-o", "pid=", "--ppid", str(pid)], capture_output=True, text=True).stdout
    except FileNotFoundError:
        pytest.skip("no ps")
    return [int(x) for x in out.split()]


def _alive(pid):
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().split()[2] != "Z"
    except OSError:
        return True


@pytest.fixture(scope="module")
def long_file(tmp_path_factory):
    """The hostile shot at five times its rate: a pointwise fit of several
    seconds, so that the signal surely arrives during it (at 20 kHz the fit
    took under a second and sometimes ended before the signal)."""
    d = tmp_path_factory.mktemp("hostile_long")
    write_shot(small_shot("straight_yaw", noise=0.001, rate=1e5, seed=1), d / "shot.h5")
    return d / "shot.h5"


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT, signal.SIGKILL])
def test_signal_during_pool_fit(long_file, tmp_path, sig):
    """A signal to the main process of a pointwise run (two pool workers):
    exit status 143/130 with its one line, no partial or temporary file, the
    old output intact, and no worker left (with SIGKILL too: they die with
    their parent)."""
    old = tmp_path / "t.h5"
    old.write_bytes(b"previous result")
    proc = subprocess.Popen([sys.executable, "-m", "magfilter", "-v", "track", str(long_file), "--method",
                             "pointwise", "--out", str(old)], stderr=subprocess.PIPE, stdout=subprocess.PIPE,
                            text=True)
    seen, deadline = "", time.time() + 300
    while time.time() < deadline and "pointwise fit" not in seen:
        seen += proc.stderr.read(1)
    assert "pointwise fit" in seen, seen
    workers = []
    while time.time() < deadline and len(workers) < 2:
        workers = _children(proc.pid)
        time.sleep(0.1)
    assert workers, "no pool workers seen"
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=120)      # stdout closes: no worker holds it
    if sig != signal.SIGKILL:
        assert proc.returncode == {signal.SIGTERM: 143, signal.SIGINT: 130}[sig], (proc.returncode, err)
        assert "no output written" in err and "Traceback" not in err, err
    t_end = time.time() + 30
    while time.time() < t_end and any(_alive(w) for w in workers):
        time.sleep(0.2)
    assert not any(_alive(w) for w in workers)
    assert old.read_bytes() == b"previous result"
    if sig != signal.SIGKILL:
        assert not list(tmp_path.glob(".*.part"))


SIGNAL_IN_THE_FORK = """
import concurrent.futures.process as cfp, functools, numpy as np
from magfilter.estimators import common
real, n = cfp.ProcessPoolExecutor._spawn_process, [0]
def spawn(self):
    n[0] += 1
    if n[0] < 2:
        return real(self)
    cfp.mp.Process(target=cfp._process_worker, args=(self._call_queue, self._result_queue, self._initializer,
                   self._initargs, self._max_tasks_per_child)).start()
    raise KeyboardInterrupt       # after the second fork, before the pool records that worker
cfp.ProcessPoolExecutor._spawn_process = spawn
try:
    with common.worker_pool(2) as pool:       # two workers whatever the CPU count
        pool.submit(functools.partial(np.sum, np.arange(10))).result()
except KeyboardInterrupt:
    print("interrupted", flush=True)
"""


@pytest.mark.skipif((multiprocessing.get_start_method(allow_none=True)
                     or multiprocessing.get_all_start_methods()[0]) != "fork",
                    reason="the pool forks its workers at the first submit only under the fork start method")
def test_a_signal_between_a_workers_fork_and_the_pools_record_does_not_hang_the_exit():
    """The window CI hit once (SIGTERM to a pointwise run printed its line,
    then the process never exited): a worker forked but not yet recorded by
    the pool is unknown to it, and the interpreter's exit joins every child
    for ever.  The parent must kill it too and exit at once."""
    try:
        run = subprocess.run([sys.executable, "-c", SIGNAL_IN_THE_FORK], capture_output=True, text=True,
                             timeout=60)
    except subprocess.TimeoutExpired:
        pytest.fail("the interrupted pool's parent did not exit (a worker outlived it)")
    assert run.returncode == 0 and "interrupted" in run.stdout, run.stderr


SIGNAL_IN_AN_AFTER_FORK_HOOK = """
import os, signal, time
from magfilter.estimators import common

def hook():
    os.kill(os.getpid(), signal.SIGINT)
    for _ in range(10000):          # Python code after the signal: its handler runs inside the hook
        pass

os.register_at_fork(after_in_parent=hook)
try:
    with common.worker_pool(2) as pool:
        pool.submit(time.sleep, 1.0).result()
    print("finished")
except KeyboardInterrupt:
    print("interrupted")
"""


@pytest.mark.skipif((multiprocessing.get_start_method(allow_none=True)
                     or multiprocessing.get_all_start_methods()[0]) != "fork",
                    reason="the pool forks its workers at the first submit only under the fork start method")
def test_a_ctrl_c_while_the_workers_are_forked_is_not_lost():
    """Python drops an exception raised in its after-fork hooks: a Ctrl-C
    whose handler ran there was lost, and the run went on to its end with
    exit 0 (CI, test_interrupted_track_leaves_no_file).  The pool holds the
    signals while it forks and delivers them after."""
    run = subprocess.run([sys.executable, "-c", SIGNAL_IN_AN_AFTER_FORK_HOOK], capture_output=True, text=True,
                         timeout=60)
    assert run.returncode == 0 and "interrupted" in run.stdout, (run.stdout, run.stderr)


A_TERMINATED_RUN_WITH_A_THREAD_LEFT = """
import threading
from magfilter import cli
threading.Thread(target=threading.Event().wait).start()     # never ends: the normal exit would wait for it
cli.main = lambda: 143                                       # the run ended by SIGTERM (its line printed)
cli.run()
"""


def test_a_run_ended_by_a_signal_exits_whatever_it_leaves_behind():
    """``magfilter`` (cli.run) leaves at once after a signal ended the run:
    the interpreter's normal exit joins every thread and child, and one the
    signal left in an odd state held it for ever (CI, session 10: a pointwise
    run printed "terminated; no output written" and never exited)."""
    try:
        run = subprocess.run([sys.executable, "-c", A_TERMINATED_RUN_WITH_A_THREAD_LEFT], capture_output=True,
                             text=True, timeout=60)
    except subprocess.TimeoutExpired:
        pytest.fail("the terminated run did not exit")
    assert run.returncode == 143, run.stderr


def test_sigterm_during_the_write_leaves_no_part(files, tmp_path, monkeypatch):
    """SIGTERM arriving while the output is being written (a slow write
    simulated in-process): the temporary goes, the old file stays."""
    old = tmp_path / "s.h5"
    old.write_bytes(b"old")
    shot = read_shot(files / "shot.h5")
    real = h5py.Group.create_group

    def slow_group(self, *a, **k):
        g = real(self, *a, **k)
        os.kill(os.getpid(), signal.SIGTERM)     # delivered while the block writes
        return g

    saved = signal.getsignal(signal.SIGTERM)
    signal.signal(signal.SIGTERM, cli._terminate)
    try:
        monkeypatch.setattr(h5py.Group, "create_group", slow_group)
        with pytest.raises(cli.Terminated):
            write_shot(shot, old)
    finally:
        signal.signal(signal.SIGTERM, saved)
    assert old.read_bytes() == b"old" and not list(tmp_path.glob(".*.part"))


def test_info_piped_into_head_and_on_a_fifo(files, tmp_path):
    fifo = tmp_path / "p"
    os.mkfifo(fifo)
    out = subprocess.run([sys.executable, "-m", "magfilter", "info", str(fifo)], capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 2 and "not a regular file" in out.stderr
    many = [str(files / "shot.h5")] * 30
    p = subprocess.Popen([sys.executable, "-m", "magfilter", "info", *many], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE)
    p.stdout.readline()
    p.stdout.close()                              # head -1
    err = p.stderr.read().decode()
    p.wait(timeout=120)
    assert "Traceback" not in err and "BrokenPipe" not in err, err


# --- 2. readers ----------------------------------------------------------------------------------------

def _edit(path, fn):
    with h5py.File(path, "r+") as f:
        fn(f)


def _replace(name, data):
    def fn(f):
        del f[name]
        f[name] = data
    return fn


def _soft(name, target):
    def fn(f):
        del f[name]
        f[name] = h5py.SoftLink(target)
    return fn


def _external(name):
    def fn(f):
        del f[name]
        f[name] = h5py.ExternalLink("elsewhere.h5", "/x")
    return fn


def _huge(f):
    del f["voltage"]
    f.create_dataset("voltage", shape=(2 ** 28, 2 ** 14), dtype="f8", chunks=(1024, 16))


def _external_storage(tmp):
    def fn(f):
        raw = tmp / "raw.bin"
        np.zeros((f["voltage"].shape[0] * f["voltage"].shape[1]), "f8").tofile(raw)
        shape = f["voltage"].shape
        del f["voltage"]
        f.create_dataset("voltage", shape=shape, dtype="f8", external=[(str(raw), 0, h5py.h5f.UNLIMITED)])
    return fn


def _bad_attr_value(f):
    f.attrs.create("scenario", np.void(b"\xff\xfe"))


def _bad_name_bytes(f):
    f.attrs["format"] = np.bytes_(b"magfilter-\xff")


def _bad_coil_name(f):
    del f["coils/name"]
    f["coils/name"] = np.array([b"\xff\xfe%d" % i for i in range(f["voltage"].shape[1])], dtype="S8")


SHOT_CASES = {
    "dangling link": (_soft("voltage", "/nowhere"), "voltage: is a dangling or looping link"),
    "looping link": (_soft("time", "/time"), "time: is a dangling or looping link"),
    "external link": (_external("voltage"), "voltage: is an external link"),
    "link inside the file": (_soft("noise_std", "/coils/turns"), None),   # allowed: it stays in the file
    "huge declared shape": (_huge, "voltage: declares shape"),
    "version 1.9": (lambda f: f.attrs.__setitem__("version", 1.9), "attr version: is 1.9"),
    "version as text": (lambda f: f.attrs.__setitem__("version", "1"), "attr version"),
    "int64 ns time": (lambda f: _replace("time", (f["time"][()] * 1e9).astype(np.int64))(f),
                      "time: is int64"),
    "undecodable format": (_bad_name_bytes, "attr format"),
    "undecodable coil name": (_bad_coil_name, "coils/name: has undecodable"),
    "string voltage": (lambda f: _replace("voltage", f["voltage"][()].astype("S8"))(f), "voltage: has dtype"),
    "nose_sign text": (lambda f: f.attrs.__setitem__("nose_sign", "up"), "attr nose_sign"),
}


@pytest.mark.parametrize("case", sorted(SHOT_CASES))
def test_hostile_shot_files(case, files, tmp_path):
    path = _copy(files, tmp_path)
    fn, expect = SHOT_CASES[case]
    _edit(path, fn)
    if expect is None:
        assert read_shot(path).n_samples > 0
        return
    with pytest.raises(MagfilterError) as e:
        read_shot(path)
    msg = str(e.value)
    assert str(path) in msg and expect in msg and "\n" not in msg, msg


def test_external_storage_not_followed(files, tmp_path):
    path = _copy(files, tmp_path)
    _edit(path, _external_storage(tmp_path))
    with pytest.raises(MagfilterError, match="outside the file"):
        read_shot(path)


def test_long_record_read_without_a_second_copy(files, tmp_path):
    """float32 voltages are read straight into float64 (HDF5 converts while
    reading): peak memory of one float64 copy, not two."""
    import tracemalloc

    path = tmp_path / "long.h5"
    n, c = 200_000, 24
    t = np.arange(n) / 1e6
    with h5py.File(path, "w") as f:
        src = h5py.File(files / "shot.h5", "r")
        for k, v in src.attrs.items():
            f.attrs[k] = v
        src.copy("coils", f)
        f["time"] = t
        f["voltage"] = np.zeros((n, c), np.float32)
        src.close()
    tracemalloc.start()
    shot = read_shot(path)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert shot.voltage.dtype == np.float64 and shot.voltage.shape == (n, c)
    assert peak < 1.5 * n * c * 8 + 4 * n * 8, peak     # one (N, C) float64 and a few (N,) arrays


TRACK_CASES = {
    "event without angles": (lambda f: [f["events/exit"].attrs.__delitem__(k) for k in list(f["events/exit"].attrs)
                                        if k != "time"], "events/exit: lacks attribute"),
    "event angle as text": (lambda f: f["events/exit"].attrs.__setitem__("yaw", "left"), "events/exit: attr yaw"),
    "event as a dataset": (lambda f: (f.__delitem__("events/exit"), f.__setitem__("events/exit", [1.0])),
                           "events/exit: expected a group"),
    "undecodable method": (lambda f: f.attrs.__setitem__("method", np.bytes_(b"\xff")), "attr method"),
}


@pytest.mark.parametrize("case", sorted(TRACK_CASES))
def test_hostile_track_files_in_info(case, files, tmp_path, refuse):
    path = _copy(files, tmp_path, "track.h5")
    if "exit" not in h5py.File(path, "r").get("events", {}):
        _edit(path, lambda f: f.create_group("events/exit").attrs.__setitem__("time", 0.01))
        _edit(path, lambda f: [f["events/exit"].attrs.__setitem__(k, 1.0)
                               for nm in ("attitude_up", "attitude_right", "pitch", "yaw", "angle_of_attack",
                                          "obliquity") for k in (nm, nm + "_std")])
    assert read_track(path).events
    fn, expect = TRACK_CASES[case]
    _edit(path, fn)
    line = refuse("info", path)
    assert "track.h5" in line and expect in line, line


def test_text_files_not_utf8_and_not_regular(files, tmp_path, refuse):
    cfg = tmp_path / "c.toml"
    cfg.write_bytes(b"[model]\nq_accel = 1e6 # \xe9t\xe9\n")
    assert "c.toml: is not UTF-8" in refuse("track", files / "shot.h5", "--method", "ukf", "--config", cfg,
                                            "--out", tmp_path / "t.h5")
    lay = tmp_path / "lay.toml"
    lay.write_bytes(b'name = "\xff"\n')
    assert "lay.toml: is not UTF-8" in refuse("simulate", "straight_yaw", "--layout", lay, "--out", tmp_path / "s.h5")
    fifo = tmp_path / "f.toml"
    os.mkfifo(fifo)
    assert "not a regular file" in refuse("track", files / "shot.h5", "--method", "ukf", "--config", fifo,
                                          "--out", tmp_path / "t.h5")


def _layout_csv(tmp_path, shot, rows=None):
    from magfilter.importers import write_csv

    path = tmp_path / "r.csv"
    write_csv(path, shot.time, {n: shot.voltage[:, c] for c, n in enumerate(shot.coils.name)})
    if rows:
        lines = path.read_text().splitlines()
        for i, text in rows.items():
            lines[i] = text
        path.write_text("\n".join(lines) + "\n")
    return path


@pytest.mark.parametrize("case,edit,expect", [
    ("inf cell", {5: None}, "is not finite"),
    ("unclosed quote", {5: '0.1,"3'}, "is not valid CSV"),
    ("NUL byte", {5: "0.1,\0"}, "NUL byte"),
])
def test_hostile_csv(case, edit, expect, shot, tmp_path, refuse):
    path = _layout_csv(tmp_path, shot)
    lines = path.read_text().splitlines()
    row = lines[5].split(",")
    lines[5] = ",".join([row[0], "inf"] + row[2:]) if case == "inf cell" else edit[5] + "," + ",".join(row[2:])
    path.write_text("\n".join(lines) + "\n")
    line = refuse("import", path, "--layout", "eight", "--out", tmp_path / "o.h5")
    assert "r.csv" in line and expect in line, line
    assert not (tmp_path / "o.h5").exists()


def test_csv_not_utf8(shot, tmp_path, refuse):
    path = _layout_csv(tmp_path, shot)
    path.write_bytes(path.read_bytes().replace(b"time", b"t\xefme", 1))
    assert "not UTF-8" in refuse("import", path, "--layout", "eight", "--out", tmp_path / "o.h5")


def test_csv_time_in_nanoseconds_warns(shot, tmp_path, cli_run):
    from magfilter.importers import write_csv

    path = tmp_path / "ns.csv"
    write_csv(path, shot.time * 1e9, {n: shot.voltage[:, c] for c, n in enumerate(shot.coils.name)})
    text = path.read_text().replace("time [s]", "time", 1)
    path.write_text(text)
    code, _, err = cli_run("import", path, "--layout", "eight", "--out", tmp_path / "o.h5", "--units", "V")
    assert code == 0 and any("time is probably in ns" in ln for ln in err), err


def test_tdms_log_lines_and_bad_data(shot, tmp_path, cli_run, refuse):
    from nptdms import ChannelObject, GroupObject, RootObject, TdmsWriter

    dt = float(shot.time[1] - shot.time[0])
    chans = [ChannelObject("g", n, shot.voltage[:, c], properties={"wf_increment": dt, "unit_string": "V"})
             for c, n in enumerate(shot.coils.name)]
    with TdmsWriter(tmp_path / "r.tdms") as w:
        w.write_segment([RootObject({}), GroupObject("g"), *chans])
    data = (tmp_path / "r.tdms").read_bytes()
    (tmp_path / "cut.tdms").write_bytes(data[:-700])        # a truncated last segment: npTDMS logs
    code, _, err = cli_run("import", tmp_path / "cut.tdms", "--layout", "eight", "--out", tmp_path / "o.h5")
    assert (code == 2 and len(err) == 1) or (code == 0 and all(ln.startswith(("warning:", str(tmp_path / "o.h5")))
                                                              or "o.h5" in ln for ln in err)), err
    chans[3] = ChannelObject("g", shot.coils.name[3], shot.voltage[:, 3],
                             properties={"wf_increment": -dt, "unit_string": "V"})
    with TdmsWriter(tmp_path / "neg.tdms") as w:
        w.write_segment([RootObject({}), GroupObject("g"), *chans])
    assert "wf_increment" in refuse("import", tmp_path / "neg.tdms", "--layout", "eight", "--out", tmp_path / "o.h5")


def test_hdf5_record_links_and_integer_time(shot, tmp_path, refuse):
    path = tmp_path / "rec.h5"
    with h5py.File(path, "w") as f:
        for c, n in enumerate(shot.coils.name):
            f[f"ch/{n}"] = shot.voltage[:, c]
        f["t"] = (shot.time * 1e9).astype(np.int64)
        f["ch/extra"] = h5py.ExternalLink("other.h5", "/x")
    line = refuse("import", path, "--layout", "eight", "--voltage-dataset", "ch", "--time-dataset", "t",
                  "--out", tmp_path / "o.h5")
    assert "ch/extra: is an external link" in line, line
    with h5py.File(path, "a") as f:
        del f["ch/extra"]
    line = refuse("import", path, "--layout", "eight", "--voltage-dataset", "ch", "--time-dataset", "t",
                  "--out", tmp_path / "o.h5")
    assert "t: is int64 with no unit" in line, line


@pytest.mark.parametrize("args,expect", [
    (("--seed", "-1"), "--seed"),
    (("--noise", "inf"), "--noise"),
    (("--noise", "nan"), "--noise"),
    (("--noise", "-0.1"), "--noise"),
])
def test_simulate_options(args, expect, tmp_path, refuse):
    assert expect in refuse("simulate", "straight_yaw", "--out", tmp_path / "s.h5", *args)


# --- 3. configuration ----------------------------------------------------------------------------------

@pytest.mark.parametrize("text,key", [
    ("[model]\nq_accel = inf\n", "model.q_accel"),
    ("[model]\nq_dipole = nan\n", "model.q_dipole"),
    ("[model]\nq_accel = -1.0\n", "model.q_accel"),
    ("[graph]\nlag = -0.001\n", "graph.lag"),
    ("[graph]\nrobust = \"tukey\"\n", "graph.robust"),
    ("[seed]\nderivative_half_width = -3\n", "seed.derivative_half_width"),
    ("[seed]\nchunk = 0\n", "seed.chunk"),
    ("[seed]\nmin_channels = 2\n", "seed.min_channels"),
    ("[ukf]\nalpha = 0\n", "ukf.alpha"),
    ("[ukf]\nbackend = \"gpu\"\n", "ukf.backend"),
    ("[ukf]\ngate = 0.0\n", "ukf.gate"),
])
def test_config_values_checked_at_load(text, key, files, tmp_path, refuse):
    cfg = tmp_path / "c.toml"
    cfg.write_text(text)
    line = refuse("track", files / "shot.h5", "--method", "ukf", "--config", cfg, "--out", tmp_path / "t.h5")
    assert f"c.toml: {key}: is" in line and ("allowed" in line or "finite" in line), line


def test_scenario_and_layout_numbers_finite(tmp_path, refuse):
    sc = tmp_path / "sc.toml"
    sc.write_text(open(_scenario_path("straight_yaw")).read().replace("start = [-4.0, 0.02, -0.01]",
                                                                        "start = [-4.0, nan, -0.01]"))
    assert "trajectory.start: is" in refuse("simulate", sc, "--out", tmp_path / "s.h5")
    sc.write_text(open(_scenario_path("straight_yaw")).read().replace("magnitude = 2.0", "magnitude = inf"))
    assert "moment.magnitude: is inf" in refuse("simulate", sc, "--out", tmp_path / "s.h5")


# --- 4. plausibility: a warning naming the cause -----------------------------------------------------------

def _warnings_of(shot, method="rts"):
    from magfilter.estimators import run_method

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        tr = run_method(shot, method)
    return {k: v for k, v in tr.info.items() if k.startswith("warning_")}, tr


def test_healthy_shot_has_no_warning(shot):
    found, tr = _warnings_of(shot)
    assert found == {} and tr.info["auto_plausibility"]


def _faulty(shot, kind):
    s = dataclasses.replace(shot, voltage=shot.voltage.copy(), time=shot.time.copy())
    if kind == "noise_std 0":
        s.noise_std = np.zeros(len(s.coils))
    elif kind == "noise_std 10x small":
        s.noise_std = shot.noise_std / 10
    elif kind == "coil 10x":
        s.voltage[:, 4] *= 10
        s.noise_std = None
    elif kind == "coil 100x":
        s.voltage[:, 9] *= 100
        s.noise_std = None
    elif kind == "microvolts":
        s.voltage *= 1e6
        s.noise_std = shot.noise_std * 1e6
    elif kind == "time in ms":
        s.time *= 1e3
    return s


@pytest.mark.parametrize("kind,attr,text", [
    ("noise_std 0", "warning_noise", "noise_std is 0"),
    ("noise_std 10x small", "warning_noise", "smaller than the record's own noise"),
    ("coil 10x", "warning_gain", "s1y x"),
    ("coil 100x", "warning_gain", "s3x x"),
    ("microvolts", "warning_moment", "uV read as V"),
    ("time in ms", "warning_time_unit", "time is probably in ms"),
])
def test_silent_wrong_answers_are_named(kind, attr, text, shot):
    found, _ = _warnings_of(_faulty(shot, kind))
    assert attr in found and text in found[attr], found


def test_gain_fault_in_the_health_table(shot, tmp_path, cli_run):
    s = _faulty(shot, "coil 100x")
    write_shot(s, tmp_path / "s.h5")
    code, out, err = cli_run("info", tmp_path / "s.h5")
    row = [ln for ln in out.splitlines() if ln.strip().startswith("s3x ")]
    assert code == 0 and row and "GAIN?" in row[0], out
    assert sum("GAIN?" in ln for ln in out.splitlines()) == 1
    assert "s3x x" in out          # and the warning names it with its factor
    write_shot(shot, tmp_path / "ok.h5")
    assert "GAIN?" not in cli_run("info", tmp_path / "ok.h5")[1]


def test_reversed_magnet_names_nose_sign(tmp_path, cli_run):
    from magfilter.scenario import load_scenario, simulate

    sc = dataclasses.replace(load_scenario("straight_yaw"), sample_rate=2e4, nose_sign=-1.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        s = simulate(sc, noise=0.001, seed=1)
    s.nose_sign = 1.0
    write_shot(s, tmp_path / "s.h5")
    code, _, err = cli_run("track", tmp_path / "s.h5", "--method", "ukf", "--out", tmp_path / "t.h5", "--quiet")
    assert code == 0 and any("set nose_sign = -1" in ln for ln in err), err
    assert "set nose_sign = -1" in read_track(tmp_path / "t.h5").info["warning_nose_sign"]
    code, out, _ = cli_run("info", tmp_path / "t.h5")
    assert "warning_nose_sign" in out


def test_library_chatter_is_not_printed(shot, tmp_path, cli_run):
    s = dataclasses.replace(shot, voltage=shot.voltage.copy())
    s.voltage[:, 0] = np.nan                     # numpy's all-NaN slice warnings inside
    write_shot(s, tmp_path / "s.h5")
    code, out, err = cli_run("info", tmp_path / "s.h5")
    assert code == 0 and not any("RuntimeWarning" in ln or "All-NaN" in ln for ln in err), err


# --- 5. causes, not symptoms ------------------------------------------------------------------------------

@pytest.mark.parametrize("kind,text", [
    ("all NaN", "every sample of every channel is missing or masked"),
    ("three coils", "the layout has 3 channels"),
    ("noise", "never rises above"),
])
def test_no_determined_sample_names_the_cause(kind, text, shot, tmp_path, undetermined):
    s = dataclasses.replace(shot, voltage=shot.voltage.copy())
    if kind == "all NaN":
        s.voltage[:] = np.nan
    elif kind == "three coils":
        s = dataclasses.replace(s, voltage=s.voltage[:, :3], coils=s.coils.subset(slice(0, 3)),
                                noise_std=None if s.noise_std is None else s.noise_std[:3])
    else:
        rng = np.random.default_rng(0)
        s.voltage += 0.05 * np.nanmax(np.abs(s.voltage)) * rng.standard_normal(s.voltage.shape)
        s.noise_std = None
    write_shot(s, tmp_path / "s.h5")
    line = undetermined("track", tmp_path / "s.h5", "--method", "ukf", "--out", tmp_path / "t.h5", "--quiet")
    assert text in line, line


def test_mains_hum_is_named(tmp_path, undetermined):
    """50 uV of 50 Hz hum (15x the white noise): the integrated field drifts
    and no fit is determined; the message names the hum, not the distance."""
    s = small_shot("straight_yaw", noise=0.001, seed=3)
    s.voltage += 50e-6 * np.sin(2 * np.pi * 50 * s.time[:, None] + 0.3 * np.arange(len(s.coils))[None])
    write_shot(s, tmp_path / "s.h5")
    line = undetermined("track", tmp_path / "s.h5", "--method", "ukf", "--out", tmp_path / "t.h5", "--quiet")
    assert "hum" in line, line


def test_sensor_on_the_line_is_named(tmp_path, undetermined):
    """An extra sensor 2 mm from the shot line: the fit fails near it, and
    the message says so rather than 'never comes close'."""
    from magfilter.config import resolve

    lay = tmp_path / "near.toml"
    lay.write_text(open(resolve("eight", "layouts")).read()
                   + "\n[[sensor]]\nposition = [0.0, 0.022, -0.01]\n")
    sc = tmp_path / "sc.toml"
    sc.write_text(open(_scenario_path("straight_yaw")).read().replace("sample_rate = 100e3", "sample_rate = 2e4"))
    code = cli.main(["simulate", str(sc), "--layout", str(lay), "--out", str(tmp_path / "s.h5")])
    assert code == 0
    line = undetermined("track", tmp_path / "s.h5", "--method", "ukf", "--out", tmp_path / "t.h5", "--quiet")
    assert "sensor" in line and "leave that sensor out" in line, line
