"""``magfilter stream``: the contract's NDJSON fields, one message per sample,
estimates equal to the filter's batch kernel, frames from stdin and ZeroMQ."""

from __future__ import annotations

import itertools
import json
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from conftest import refused, run_cli, small_shot

from magfilter.config import load_config
from magfilter.estimators.kalman import consider_path, run_filter
from magfilter.estimators.ukf import Observations, Tracker, track
from magfilter.io import write_shot

FIELDS = {"t", "state", "std", "valid", "latency_s"}


@pytest.fixture(scope="module")
def shot_file(tmp_path_factory):
    shot = small_shot("straight_yaw", noise=0.01, seed=1)
    path = tmp_path_factory.mktemp("stream") / "shot.h5"
    write_shot(shot, path)
    return shot, path


def messages(text: str) -> list[dict]:
    return [json.loads(ln) for ln in text.splitlines() if ln.strip()]


def last_by_time(msgs: list[dict]) -> dict[float, dict]:
    out = {}
    for m in msgs:
        out[m["t"]] = m
    return out


def test_replay_publishes_the_contract_fields_for_every_sample(shot_file):
    shot, path = shot_file
    out = run_cli("stream", path, "--publish", "-")
    assert out.returncode == 0, out.stderr
    msgs = messages(out.stdout)
    assert all(set(m) == FIELDS for m in msgs)
    final = last_by_time(msgs)
    assert sorted(final) == list(shot.time)               # every sample, none dropped
    valid = np.array([final[t]["valid"] for t in shot.time])
    assert valid.any() and not valid[0]
    k = int(np.argmax(valid))
    assert valid[k:].all()                                 # once running, always running
    assert all(m["state"] is None and m["std"] is None for m in msgs if not m["valid"])
    assert all(len(m["state"]) == 12 and len(m["std"]) == 12 and m["latency_s"] >= 0 for m in msgs if m["valid"])
    assert "1600 samples in" in out.stderr and "nothing dropped" in out.stderr


@pytest.mark.parametrize("consider", ["auto", "all"])
def test_streamed_estimates_equal_the_filter_kernel_from_the_trackers_start(shot_file, tmp_path, consider):
    """The stream is the Tracker step by step, which must equal one batch
    pass of the filter kernel from the Tracker's own seed (1e-9 of the std);
    its covariances carry the pre-trigger offsets' error with ``[ukf]
    consider_offsets = "all"``, not by default (``"auto"`` is ``"start"`` in a
    stream).  The term starts from the batch start's own sensitivity to
    the offsets it was fitted about as exact (``[ukf] consider_start =
    "window"``, the default: ``Tracker.start_sensitivity``, seeding the
    reference recursion here), worked out only where the term is published
    (``"auto"``: none)."""
    shot, path = shot_file
    conf = tmp_path / "consider.toml"
    conf.write_text(f'[ukf]\nconsider_offsets = "{consider}"\n')
    out = run_cli("stream", path, "--publish", "-", "--config", str(conf))
    final = last_by_time(messages(out.stdout))
    ref = Tracker(shot.coils, load_config(overrides={"ukf": {"consider_offsets": consider}}),
                  noise_std=shot.noise_std)
    for t, v in zip(shot.time, shot.voltage):
        ref.step(t, v)
    assert (ref.start_sensitivity is not None) == (consider == "all")
    assert ("auto_consider_start" in ref.start_info) == (consider == "all")
    cfg, u = ref.cfg, ref.cfg.ukf
    run = run_filter(shot, cfg.model.q_accel, cfg.model.q_dipole, ref.init, ref._ch,
                     u.alpha, u.beta, u.kappa, u.gate)
    ks = [k for k, t in enumerate(shot.time) if final[t]["valid"]]
    assert ks[0] == ref.init[0]
    x = np.array([final[shot.time[k]]["state"] for k in ks])
    s = np.array([final[shot.time[k]]["std"] for k in ks])
    # with [ukf] consider_offsets = "all" the published covariances carry the pre-trigger offsets' error
    sens, sig2 = consider_path(run, shot, ref._ch, float(cfg.model.model_error), start=ref.start_sensitivity)
    assert np.any(sens[-1] != 0)
    sk = sens[np.asarray(ks) - run.k0] * (consider == "all")
    sd = np.sqrt(np.einsum("nii->ni", run.p[ks] + np.einsum("nic,c,njc->nij", sk, sig2, sk)))
    assert np.max(np.abs(x - run.x[ks]) / sd) < 1e-9
    assert np.max(np.abs(s - sd) / sd) < 1e-9


def test_streamed_estimates_equal_track_ukf(shot_file):
    shot, path = shot_file
    final = last_by_time(messages(run_cli("stream", path, "--publish", "-").stdout))
    tr = track(shot, load_config())
    ks = np.flatnonzero(tr.valid)
    assert all(final[shot.time[k]]["valid"] for k in ks)
    x = np.array([final[shot.time[k]]["state"] for k in ks])
    sd = np.sqrt(np.einsum("nii->ni", tr.covariance[ks]))
    assert np.max(np.abs(x - tr.state[ks]) / sd) < 1e-9


def test_every_kth_sample(shot_file):
    shot, path = shot_file
    msgs = messages(run_cli("stream", path, "--every", "7").stdout)
    idx = {t: k for k, t in enumerate(shot.time)}
    assert {idx[m["t"]] % 7 for m in msgs} == {0}
    assert len(last_by_time(msgs)) == len(range(0, shot.n_samples, 7))


def test_frames_from_stdin(shot_file, tmp_path):
    shot, _ = shot_file
    frames = shot.voltage.astype("<f4").tobytes()
    out = subprocess.run([sys.executable, "-m", "magfilter", "stream", "--stdin", "--layout", "eight",
                          "--sample-rate", str(shot.sample_rate)], input=frames, capture_output=True,
                         timeout=300, check=False)
    assert out.returncode == 0, out.stderr
    final = last_by_time(messages(out.stdout.decode()))
    assert len(final) == shot.n_samples and any(m["valid"] for m in final.values())
    assert b"fell behind on" in out.stderr
    line = refused("stream", "--stdin")
    assert "--layout" in line
    bad = subprocess.run([sys.executable, "-m", "magfilter", "stream", "--stdin", "--layout", "eight",
                          "--sample-rate", "1e5"], input=frames[:4 * 24 * 3 + 10], capture_output=True,
                         timeout=300, check=False)
    assert bad.returncode == 2 and b"ends inside a frame" in bad.stderr and b"Traceback" not in bad.stderr


def published_endpoint(proc: subprocess.Popen) -> str:
    """The address a ``magfilter stream --publish tcp://127.0.0.1:0`` bound:
    its first ``publishing on ENDPOINT`` line on standard error (written
    before it waits for a subscriber; the port the kernel gave, so no other
    process can take it between a probe and the bind)."""
    seen = []
    for raw in iter(proc.stderr.readline, b""):
        line = raw.decode(errors="replace").strip()
        seen.append(line)
        if line.startswith("publishing on tcp://"):
            endpoint = line.split("publishing on ", 1)[1]
            assert not endpoint.endswith(":0"), endpoint
            return endpoint
    raise AssertionError(f"the stream never reported its endpoint: {seen}")


def until_end(sink, proc: subprocess.Popen, limit: float = 600.0) -> list[bytes]:
    """The messages ``sink`` receives up to the stream's empty end message,
    or until ``proc`` has exited and nothing more comes (or ``limit`` s):
    no timeout between two messages, which a fresh process compiling its
    kernels on a loaded machine can exceed (a fixed 60 s poll cut a stream
    short once, at load 8)."""
    got, end = [], time.monotonic() + limit
    while time.monotonic() < end:
        if sink.poll(1000):
            m = sink.recv()
            if not m:
                break
            got.append(m)
        elif proc.poll() is not None and not sink.poll(1000):
            break
    return got


def test_frames_and_estimates_over_zeromq(shot_file):
    zmq = pytest.importorskip("zmq")
    shot, _ = shot_file
    n = 400
    ctx = zmq.Context.instance()
    src = ctx.socket(zmq.XPUB)
    src_port = src.bind_to_random_port("tcp://127.0.0.1")
    sink = ctx.socket(zmq.SUB)
    sink.setsockopt(zmq.SUBSCRIBE, b"")
    proc = subprocess.Popen([sys.executable, "-m", "magfilter", "stream", "--subscribe",
                             f"tcp://127.0.0.1:{src_port}", "--layout", "eight", "--sample-rate",
                             str(shot.sample_rate), "--publish", "tcp://127.0.0.1:0",   # a port the kernel gives
                             "--wait-subscriber", "60"], stderr=subprocess.PIPE)
    try:
        sink.connect(published_endpoint(proc))
        assert src.poll(60000), "the stream never subscribed"
        src.recv()
        got = []

        def collect():
            got.extend(json.loads(m) for m in until_end(sink, proc))

        th = threading.Thread(target=collect)
        th.start()
        v = shot.voltage[:n].astype("<f4")
        for i in range(0, n, 50):                   # several frames per message
            src.send(v[i:i + 50].tobytes())
        src.send(b"")
        th.join(660)                                # until_end returns within its 600 s limit
        assert proc.wait(120) == 0
    finally:
        proc.kill()
        src.close(linger=0)
        sink.close(linger=0)
    assert len(last_by_time(got)) == n
    assert all(set(m) == FIELDS for m in got)


def test_tracker_masks_what_track_ukf_masks():
    """One measurement object: a dead channel, NaN samples and a clipped run
    (the channel held at its rail) are masked alike by the Tracker fed
    sample by sample and by ``track --method ukf``; the estimates agree to
    1e-9 of their std, and the clipped run (but its first two samples) and
    the dead channel are left out of the updates."""
    shot = small_shot("straight_yaw", noise=0.01, seed=1)
    v = shot.voltage.copy()
    v[:, 5] = 0.003                                            # dead
    k_peak = int(np.argmax(np.abs(v[:, 2])))
    rail = float(v[k_peak, 2])
    v[k_peak:k_peak + 6, 2] = rail                             # clipped at its rail
    v[k_peak + 20:k_peak + 23, 7] = np.nan                     # missing
    import dataclasses

    faulty = dataclasses.replace(shot, voltage=v)
    tr = track(faulty, load_config())
    ref = Tracker(faulty.coils, noise_std=faulty.noise_std)
    got = {}
    for t, row in zip(faulty.time, v):
        for e in ref.step(t, row):
            got[e.index] = e
    ks = np.flatnonzero(tr.valid)
    assert ks.size > 100 and set(ks) <= set(got)
    x = np.array([got[k].state for k in ks])
    sd = np.sqrt(np.einsum("nii->ni", tr.covariance[ks]))
    assert np.max(np.abs(x - tr.state[ks]) / sd) < 1e-9
    assert ref.meas.whole[5] and ref.meas.clipped[2] == 4 and tr.info["causal_clipped_samples"] == 4
    mask = Observations(faulty.coils, ref._ch).whiten(v)[1]
    assert not mask[:, 5].any() and not mask[k_peak + 2:k_peak + 6, 2].any() and mask[k_peak:k_peak + 2, 2].all()
    assert not mask[k_peak + 20:k_peak + 23, 7].any()
    assert max(got[k].channels_used for k in ks) <= len(faulty.coils) - 1


# --------------------------------------------------------------------------
# the compiled step (magfilter.estimators.causal_kernel) against the numpy
# and Python code it replaces


def _awkward_record(rng, n=400, c=6):
    """Voltages with NaN and inf samples, runs held at a rail, a constant
    channel and a channel that starts missing."""
    v = rng.normal(size=(n, c)).cumsum(axis=0)
    v[50:60, 1] = v[:, 1].max() + 1.0             # held at its (new) running maximum
    v[200:203, 1] = v[:, 1].min() - 1.0           # three at a new minimum
    v[100:104, 2] = np.nan
    v[150, 3] = np.inf
    v[151, 3] = -np.inf
    v[:, 4] = 0.25                                # constant throughout
    v[:30, 5] = np.nan                            # no finite sample at first
    v[300:310, 5] = v[299, 5]                     # held, not at an extreme
    return v


def _channels(c, whole=(4,)):
    import types

    ch = types.SimpleNamespace(offset=np.linspace(-0.1, 0.1, c), noise=np.linspace(0.5, 1.5, c))
    w = np.zeros(c, bool)
    w[list(whole)] = True
    ch.whole_channel = lambda: w
    return ch


def test_compiled_whitening_equals_the_numpy_whitening():
    import types

    from magfilter.estimators.causal_kernel import whiten_one

    rng = np.random.default_rng(3)
    v = _awkward_record(rng)
    c = v.shape[1]
    coils = types.SimpleNamespace(position=rng.normal(size=(c, 3)), axis=np.tile([0.0, 0.0, 1.0], (c, 1)),
                                  sensitivity=np.ones(c))
    ch = _channels(c)
    ref = Observations(coils, ch)
    z_ref, m_ref = ref.whiten(v[:7])                # a block, then one sample at a time
    z_ref = list(z_ref)
    m_ref = list(m_ref)
    for row in v[7:]:
        z, m = ref.whiten(row)
        z_ref.append(z[0])
        m_ref.append(m[0])
    ob = Observations(coils, ch)
    ob.whiten(v[:7])
    got_z, got_m = [], []
    for row in v[7:]:
        z, m = np.zeros(c), np.zeros(c, bool)
        whiten_one(np.ascontiguousarray(row), ob.offset, ob.noise, ob.whole.astype(np.int64), ob._hi, ob._lo,
                   ob._last, ob.clipped, z, m)
        got_z.append(z)
        got_m.append(m)
    assert np.array_equal(np.array(got_z), np.array(z_ref[7:]))
    assert np.array_equal(np.array(got_m), np.array(m_ref[7:]))
    assert np.array_equal(ob.clipped, ref.clipped) and ref.clipped[1] == 8 + 1 and ref.clipped[5] == 0
    assert np.array_equal(ob._hi, ref._hi) and np.array_equal(ob._lo, ref._lo)
    assert np.array_equal(ob._last, ref._last, equal_nan=True)


def _watch_reference(nis, dof, window, bound_of, armed=True):
    """The Tracker's former Python divergence watch: the first sample whose
    trailing window of NIS leaves its bound, or -1."""
    ring_n, ring_d, ring_ok = [], [], []
    for k, (a, d) in enumerate(zip(nis, dof)):
        ok = d > 0 and np.isfinite(a)
        ring_n.append(a if ok else 0.0)
        ring_d.append(d if ok else 0.0)
        ring_ok.append(ok)
        if len(ring_ok) > window + 1:
            del ring_n[0], ring_d[0], ring_ok[0]
        if not armed or len(ring_ok) <= window or not all(ring_ok[1:]):
            continue
        if sum(ring_n[1:]) > bound_of(round(sum(ring_d[1:]))):
            return k
    return -1


@pytest.mark.parametrize("case", ["calm", "diverges", "gaps", "disarmed"])
def test_compiled_divergence_watch_equals_the_python_watch(case):
    from scipy.stats import chi2

    from magfilter.estimators.causal_kernel import watch_push, watch_run
    from magfilter.estimators.trajectory import RECOVER_PROB

    rng = np.random.default_rng({"calm": 1, "diverges": 2, "gaps": 3, "disarmed": 2}[case])
    window, c, n = 20, 8, 300
    dof = rng.integers(5, c + 1, n).astype(float)
    nis = rng.chisquare(dof)
    if case in ("diverges", "disarmed"):
        nis[200:] *= 4.0
    if case == "gaps":
        nis[40:45] = np.nan
        dof[90:92] = 0.0
        nis[150:] *= 4.0
    armed = case != "disarmed"
    bound = chi2.ppf(RECOVER_PROB, np.maximum(np.arange(window * c + 1), 1))
    expect = _watch_reference(nis, dof, window, lambda d: float(chi2.ppf(RECOVER_PROB, max(d, 1))), armed)
    assert (expect > 0) == (case in ("diverges", "gaps"))
    ring = (np.zeros(window + 1), np.zeros(window + 1), np.zeros(window + 1, np.int64), np.zeros(1, np.int64))
    assert watch_run(nis, dof, *ring, armed, bound) == expect
    ring = (np.zeros(window + 1), np.zeros(window + 1), np.zeros(window + 1, np.int64), np.zeros(1, np.int64))
    flags = [watch_push(a, d, *ring, armed, bound) for a, d in zip(nis, dof)]
    assert (int(np.argmax(flags)) if any(flags) else -1) == expect


def test_compiled_step_equals_the_kernel_loop_one_sample_at_a_time():
    """Each running step of the Tracker equals the filter kernel's loop
    (:func:`_run`) called for that one sample from the same posterior, with
    the numpy whitening: mean, covariance, NIS, channels used, gated channels."""
    from magfilter.estimators.filter_kernels import DIPOLE, NO_SOURCE
    from magfilter.estimators.kalman import UPDATES, _run, new_outputs

    shot = small_shot("straight_yaw", noise=0.01, seed=2)
    # the filter's own posterior is published as it is without the consider term of the pre-trigger's
    # offsets (test_streamed_estimates_equal_the_filter_kernel_from_the_trackers_start checks it with)
    cfg = load_config().replace(ukf={"consider_offsets": "start"})
    tr = Tracker(shot.coils, cfg, noise_std=shot.noise_std)
    k = 0
    while not tr.running:
        tr.step(shot.time[k], shot.voltage[k])
        k += 1
    assert tr._cons is None
    ref = Observations(shot.coils, tr._ch)
    ref.whiten(shot.voltage[:k])
    o, sc = tr._opts, tr._scale
    wm, wc, spread = tr._w
    out = new_outputs(2, len(shot.coils))
    out.x[0] = tr._state[0] / sc
    out.p[0] = tr._state[1] / np.outer(sc, sc)
    checked = 0
    for j in range(k, min(k + 120, shot.n_samples)):
        z, m = ref.whiten(shot.voltage[j][None])
        zz, mm = np.zeros((2, z.shape[1])), np.zeros((2, z.shape[1]), bool)
        zz[1], mm[1] = z[0], m[0]
        out.rejected[1] = False
        _run(DIPOLE, ref.params, NO_SOURCE, out.x[0], out.p[0], np.array([0.0, shot.time[j] - shot.time[j - 1]]),
             zz, mm, tr._qa, tr._qd, sc, o["model_error"], float(o["gate"]), UPDATES[o["update"]], o["iterations"],
             wm, wc, spread, np.zeros((0, 12)), 1, out, False)
        out.x[0], out.p[0] = out.x[1], out.p[1]
        (e,) = tr.step(shot.time[j], shot.voltage[j])
        sd = np.sqrt(np.diag(e.covariance))
        assert np.max(np.abs(e.state - out.x[1] * sc) / sd) < 1e-12
        assert np.max(np.abs(e.covariance - out.p[1] * np.outer(sc, sc)) / np.outer(sd, sd)) < 1e-12
        assert e.nis == pytest.approx(out.nis[1], rel=1e-12) and e.channels_used == out.n_used[1]
        assert np.array_equal(e.rejected, out.rejected[1])
        checked += 1
    assert checked == 120 and np.array_equal(tr.meas.clipped, ref.clipped)


def test_compiled_lines_are_the_json_encoding():
    """The compiled lines parse to what ``json.dumps`` of the same fields
    gives, number for number (every double read back exactly);
    non-finite values become null; a waiting sample's state and std are
    null; a number outside the formatter's range goes through json.dumps."""
    from magfilter.ndjson import LINE_BYTES, POW_HI, POW_LO, lines
    from magfilter.stream import _Lines, message

    rng = np.random.default_rng(5)
    n = 400
    x = rng.normal(size=(n, 12)) * 10.0 ** rng.integers(-12, 8, (n, 12))
    cov = np.zeros((n, 12, 12))
    cov[:, np.arange(12), np.arange(12)] = rng.random((n, 12)) * 10.0 ** rng.integers(-20, 4, (n, 12))
    cov[0, 3, 3] = 0.0
    cov[1, 4, 4] = -1e-30                                 # clipped to 0, as np.clip
    x[2, 2] = np.nan
    x[3, 5] = -np.inf
    cov[4, 6, 6] = np.nan
    x[5, 0] = -0.0
    t = np.arange(n) / 1e5 + rng.random(n) * 1e-7
    lat = rng.random(n) * 1e-3
    has = np.ones(n, bool)
    has[7] = False
    valid = rng.random(n) < 0.5
    out, ends, ok = np.empty(n * LINE_BYTES, np.uint8), np.empty(n, np.int64), np.empty(n, bool)
    nb = lines(t, x, cov, has, valid, lat, out, ends, ok, POW_HI, POW_LO)
    text = out[:nb].tobytes().decode()
    assert ok.all() and ends[-1] == nb and text.count("\n") == n
    for i, ln in enumerate(text.splitlines()):
        got = json.loads(ln)
        ref = json.loads(message(t[i], x[i] if has[i] else None, cov[i], valid[i], lat[i]))
        assert set(got) == FIELDS and got == ref, i
        assert str(got) == str(ref)                       # -0.0 and None where json.dumps has them
    assert json.loads(text.splitlines()[7])["state"] is None
    assert json.loads(text.splitlines()[2])["state"][2] is None
    # every double of every magnitude in range reads back as itself
    vals = rng.normal(size=(2000, 12)) * 10.0 ** rng.uniform(-270, 270, (2000, 12))
    out2 = np.empty(2000 * LINE_BYTES, np.uint8)
    e2, ok2 = np.empty(2000, np.int64), np.empty(2000, bool)
    nb = lines(vals[:, 0].copy(), vals, np.zeros((2000, 12, 12)), np.ones(2000, bool), np.ones(2000, bool),
               np.zeros(2000), out2, e2, ok2, POW_HI, POW_LO)
    back = np.array([json.loads(ln)["state"] for ln in out2[:nb].tobytes().decode().splitlines()])
    assert ok2.all() and np.array_equal(back, vals)
    # out of range: the line goes through json.dumps
    x[9, 1] = 1e-300
    buf, ends, ok = _Lines().format(t[:12], x[:12], cov[:12], has[:12], valid[:12], lat[:12])
    got = [json.loads(ln) for ln in buf.tobytes().decode().splitlines()]
    assert not ok[9] and ok[:9].all() and got[9]["state"][1] == 1e-300 and len(got) == 12
    assert ends[-1] == buf.size and all(set(m) == FIELDS for m in got)


def _reference_number(x: float, n: int, e: int) -> str:
    """The formatter's text of ``x`` from its 17 digits ``n`` and leading power of ten ``e`` (Python)."""
    if not np.isfinite(x):
        return "null"
    if x == 0.0:
        return "-0.0" if np.signbit(x) else "0.0"
    d = str(n)
    keep = max(len(d.rstrip("0")), 1)
    sign = "-" if x < 0 else ""
    if -4 <= e < 16:
        if e >= 0:
            return sign + d[:e + 1] + "." + d[e + 1:max(keep, e + 2)]
        return sign + "0." + "0" * (-e - 1) + d[:keep]
    return sign + d[0] + "." + d[1:max(keep, 2)] + ("e-" if e < 0 else "e+") + f"{abs(e):02d}"


def test_compiled_lines_are_the_text_of_their_digits():
    """The compiled lines are, byte for byte, the line written in Python
    from the formatter's own 17 digits of each number (``_digits``): the
    keys, separators, signs, trailing zeros dropped, plain notation from
    1e-4 to below 1e16, exponents of one to three digits, null, -0.0 and
    0.0; so that a faster writing of the digits cannot change the text."""
    from magfilter.ndjson import LINE_BYTES, POW_HI, POW_LO, _digits, lines

    rng = np.random.default_rng(11)
    n = 300
    x = rng.normal(size=(n, 12)) * 10.0 ** rng.integers(-270, 270, (n, 12))
    x[:100] = rng.normal(size=(100, 12)) * 10.0 ** rng.integers(-7, 18, (100, 12))
    x[100:110] = np.round(x[100:110] * 1e3) / 8                # short decimals: trailing zeros
    x[110, :4] = [1e16, 9999999999999998.0, 1e-4, 9.999999999999999e-5]   # the notation's edges
    x[111, :4] = [-0.0, 0.0, np.nan, -np.inf]
    cov = np.zeros((n, 12, 12))
    cov[:, np.arange(12), np.arange(12)] = rng.random((n, 12)) * 10.0 ** rng.integers(-30, 8, (n, 12))
    cov[112, 0, 0] = -1.0                                     # std 0.0, as np.clip
    t = np.arange(n) / 1e5
    lat = rng.random(n) * 10.0 ** rng.integers(-7, 1, n)
    has = rng.random(n) < 0.9
    valid = rng.random(n) < 0.5
    out, ends, ok = np.empty(n * LINE_BYTES, np.uint8), np.empty(n, np.int64), np.empty(n, bool)
    nb = lines(t, x, cov, has, valid, lat, out, ends, ok, POW_HI, POW_LO)
    assert ok.all()
    got = out[:nb].tobytes().decode().splitlines()
    std = np.sqrt(np.clip(np.diagonal(cov, axis1=1, axis2=2), 0.0, None))
    for i in range(n):
        vals = np.concatenate([[t[i], lat[i]], x[i], std[i]])
        safe = np.where(np.isfinite(vals) & (vals != 0.0), vals, 1.0)
        ns, ex = np.empty(26, np.int64), np.empty(26, np.int64)
        _digits(safe, 26, POW_HI, POW_LO, ns, ex)
        num = [_reference_number(v, a, b) for v, a, b in zip(vals, ns, ex)]
        body = (', "state": [' + ", ".join(num[2:14]) + '], "std": [' + ", ".join(num[14:]) + "]" if has[i]
                else ', "state": null, "std": null')
        ref = ('{"t": ' + num[0] + body + (', "valid": true' if valid[i] else ', "valid": false') +
               ', "latency_s": ' + num[1] + "}")
        assert got[i] == ref, i


@pytest.mark.parametrize("disturbed", [False, True])
def test_step_block_equals_step_sample_by_sample_to_the_bit(disturbed):
    """:meth:`Tracker.step_block` over blocks of uneven sizes returns what
    :meth:`Tracker.step` returns sample by sample, one list after the other,
    equal to the bit (the start's backlog included; disturbed: 20 samples
    shifted by 20 noise deviations on every channel while running, so that
    the divergence watch fires inside a block and a re-seed is sought)."""
    from magfilter.estimators.ukf import Estimates

    shot = small_shot("straight_yaw", noise=0.01, seed=2)
    volts = shot.voltage.copy()
    if disturbed:
        volts[780:800] += 20 * shot.noise_std
    # with the consider term on every sample (the whole-record run's "auto" choice)
    cfg = load_config().replace(ukf={"consider_offsets": "all"})
    one = Tracker(shot.coils, cfg, noise_std=shot.noise_std)
    ref = Estimates.join([Estimates.of(one.step(t, v), len(shot.coils)) for t, v in zip(shot.time, volts)],
                         len(shot.coils))
    blk = Tracker(shot.coils, cfg, noise_std=shot.noise_std)
    rng = np.random.default_rng(3)
    cuts = np.cumsum(rng.integers(1, 40, shot.n_samples))
    cuts = np.concatenate([[0], cuts[cuts < shot.n_samples], [shot.n_samples]])
    got = Estimates.join([blk.step_block(shot.time[a:b], volts[a:b]) for a, b in itertools.pairwise(cuts)],
                         len(shot.coils))
    assert (one._seek is not None or bool(one.recoveries)) == disturbed
    assert one._seek == blk._seek and one.recoveries == blk.recoveries and one.attempts == blk.attempts
    assert one.running and blk.running and len(ref) > 500
    for f in ("time", "state", "covariance", "valid", "nis", "channels_used", "index", "rejected"):
        a, b = getattr(ref, f), getattr(got, f)
        assert a.shape == b.shape and np.array_equal(a, b, equal_nan=f not in ("valid", "rejected")), f
    assert one.repairs == blk.repairs and one.samples == blk.samples == shot.n_samples
    assert np.array_equal(one.meas.clipped, blk.meas.clipped)
    assert np.array_equal(one._state[0], blk._state[0]) and np.array_equal(one._state[1], blk._state[1])
    # the whole-record causal run (track --method ukf) keeps each sample's last estimate
    import dataclasses

    from magfilter.estimators.ukf import causal_run

    run = causal_run(dataclasses.replace(shot, voltage=volts), one.cfg)[0]
    last = {int(k): j for j, k in enumerate(ref.index)}
    ks = np.array(sorted(last))
    js = np.array([last[k] for k in ks])
    assert np.array_equal(run.x[ks], ref.state[js]) and np.array_equal(run.p[ks], ref.covariance[js])
    assert np.array_equal(run.nis[ks], ref.nis[js], equal_nan=True) and np.isnan(run.x[:ks[0]]).all()


def test_stream_counts_what_fell_behind_and_drops_nothing(shot_file):
    """Every sample reaches ``send`` (a plain callable: one line each), and
    the messages whose latency passed the budget are the ones counted as
    fell behind (a budget between the shortest and longest latency)."""
    from magfilter.stream import replay, run_stream

    shot, _ = shot_file
    got: list[str] = []
    st = run_stream(shot.coils, replay(shot, 0.0, block=16), got.append, noise_std=shot.noise_std)
    lat = np.asarray(st.latencies)
    assert st.behind == 0 and st.messages == len(got) == lat.size and st.samples == shot.n_samples
    budget = float(np.median(lat))
    got2: list[str] = []
    st2 = run_stream(shot.coils, replay(shot, 0.0, block=16), got2.append, noise_std=shot.noise_std,
                     period=1e-9, budget=budget)
    lat2 = np.asarray(st2.latencies)
    assert 0 < st2.behind == int(np.sum(lat2 > budget)) < st2.messages == len(got2)
    assert sorted(last_by_time(messages("\n".join(got2)))) == list(shot.time)
    assert [json.loads(a)["state"] for a in got] == [json.loads(b)["state"] for b in got2]


def _consider_loop(times, t_prev, sens, x, params, used, p, sig2, me, path):
    """``Tracker._consider``'s loop in numpy (the reference of the compiled
    one): the Jacobians at the linearisation points ``x``, the channels
    ``used``."""
    from magfilter.estimators import filter_kernels, kalman
    from magfilter.models import transition

    m, c = x.shape[0], sens.shape[1]
    h, jac = np.empty((m, c)), np.empty((m, c, 12))
    kalman._jacobians(filter_kernels.DIPOLE, params, filter_kernels.NO_SOURCE, np.ascontiguousarray(x, dtype=float), h, jac,
                      np.zeros((0, c, 0)))
    dts = np.diff(np.r_[t_prev, times])
    for i in range(p.shape[0]):
        if i > 0 or np.isfinite(t_prev):
            sens = transition(float(dts[i])) @ sens
        u = used[i]
        hu = jac[i, u]
        k = (p[i] @ hu.T) / (1.0 + (me * h[i, u]) ** 2)[None]
        sens = sens - k @ (hu @ sens)
        sens[:, u] -= k
        p[i] += (sens * sig2[None]) @ sens.T
        if path.shape[0] == p.shape[0]:
            path[i] = sens
    return sens


def test_the_compiled_consider_term_equals_the_numpy_loop(monkeypatch):
    """On a late start whose offsets the batch start estimated (the consider
    term in use), the compiled ``_consider_run`` (the start's backlog; the
    running step carries the term on from its sensitivity) widens the
    published covariances as the numpy loop does, to rounding; the states
    are the same."""
    import dataclasses
    import warnings

    from magfilter.estimators import kalman, ukf
    from magfilter.scenario import load_scenario, simulate

    sc = dataclasses.replace(load_scenario("straight_yaw"), start_distance=0.7, pretrigger=0, offsets=0.002)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        shot = simulate(sc, noise=0.001, seed=sc.seed)
    # (the offsets taken as exact: track's "auto" carries them as states on this record)
    cfg = ukf.as_config({"seed": {"workers": 1}, "ukf": {"offset_states": "off"}})
    run, tr = ukf.causal_run(shot, cfg)
    assert tr._cons is not None
    monkeypatch.setattr(kalman, "consider_run", _consider_loop)
    monkeypatch.setattr(ukf, "consider_run", _consider_loop)
    ref, _ = ukf.causal_run(shot, cfg)
    ks = np.flatnonzero(run.processed)
    np.testing.assert_array_equal(run.x[ks], ref.x[ks])
    scale = np.sqrt(np.einsum("nii->ni", ref.p[ks]))
    widened = ref.p[ks] / (scale[:, :, None] * scale[:, None, :])
    assert np.max(np.abs(run.p[ks] / (scale[:, :, None] * scale[:, None, :]) - widened)) < 1e-10


def test_the_consider_update_through_the_factors_equals_the_gain_form():
    """``_consider_update_sqrt`` (the running step's term for an iterated
    update, through ``L``, ``U`` and ``A``) against ``_consider_update`` (the
    gain ``K = P H^T R^-1`` from the posterior ``L M^-1 L^T``) on 30 channels,
    24 of them used (one with a model-error weight), a prior of condition
    ~1e6 and a scaled state: the sensitivity within 1e-10 of each row's
    largest entry, the widened covariance within 1e-10 of ``sd_i sd_j``."""
    from magfilter.estimators import kalman

    rng = np.random.default_rng(11)
    n, c = 12, 30
    scale = 10.0 ** rng.uniform(-4, 1, n)
    q, _ = np.linalg.qr(rng.standard_normal((n, n)))
    lo = np.linalg.cholesky(q @ np.diag(10.0 ** rng.uniform(-3, 3, n)) @ q.T)      # scaled prior factor
    jac = rng.standard_normal((c, n))                                              # dh/dx, scaled states
    use = np.sort(rng.choice(c, 24, replace=False)).astype(np.int64)
    rw = np.ones(24)
    rw[5] = 0.7
    at = np.ascontiguousarray((rw[:, None] * (jac[use] @ lo)).T)
    um = np.linalg.cholesky(np.eye(n) + at @ at.T)
    post = lo @ np.linalg.solve(um @ um.T, lo.T)
    p_si = post * np.outer(scale, scale)
    s0 = rng.standard_normal((n, c)) * scale[:, None]
    sig2 = rng.uniform(0.1, 2.0, c)
    # the gain form: its Jacobian rows in SI, R^-1 times them
    hu = np.zeros((c, n))
    hw = np.zeros((c, n))
    hu[:24] = jac[use] / scale
    hw[:24] = rw[:, None] ** 2 * hu[:24]
    ref_s, ref_p = s0.copy(), p_si.copy()
    ref_s, _ = kalman.consider_update(ref_s, np.empty((n, c)), hu, hw, np.empty((c, n)), np.empty((n, n)),
                                      np.empty((n, n)), use.copy(), 24, ref_p, sig2)
    got_s, got_p = s0.copy(), p_si.copy()
    kalman.consider_update_sqrt(got_s, np.empty((n, c)), lo, um, np.pad(at, ((0, 0), (0, c - 24))), rw, use, 24,
                                scale, got_p, sig2)
    assert np.max(np.abs(got_s - ref_s) / np.abs(ref_s).max(axis=1, keepdims=True)) < 1e-10
    sd = np.sqrt(np.diag(ref_p))
    assert np.max(np.abs(got_p - ref_p) / np.outer(sd, sd)) < 1e-10
    assert np.max(np.abs(ref_p - p_si) / np.outer(sd, sd)) > 1e-3           # the term is not negligible here


def _long_record(lead: int, tail: int):
    """straight_yaw (24 coils) with ``lead`` quiet samples before it and
    ``tail`` after it (noise about the pre-trigger's mean), 20 samples
    shifted by 20 noise deviations during the passage (the divergence watch
    fires, a re-seed follows) and a clipped run at the running extreme on one
    channel at sample 300 (long gone from a short ring by the re-seed)."""
    shot = small_shot("straight_yaw", noise=0.01, seed=2)
    rng = np.random.default_rng(5)
    c, dt = len(shot.coils), shot.time[1] - shot.time[0]
    off = shot.voltage[:100].mean(axis=0)
    v = np.vstack([off + shot.noise_std * rng.standard_normal((lead, c)), shot.voltage,
                   off + shot.noise_std * rng.standard_normal((tail, c))])
    t = shot.time[0] + dt * (np.arange(v.shape[0]) - lead)
    v[lead + 780:lead + 800] += 20 * shot.noise_std
    v[300:306, 3] = v[:300, 3].max()
    return shot, t, v


def test_a_running_tracker_holds_memory_flat_with_the_record_length():
    """Once running, the Tracker holds its last ``history`` samples only
    (and up to ``HISTORY_SLACK`` more):
    the memory it allocates (traced) grows by less than 60 kB from 6,000 to
    16,600 samples, where holding every sample would take 2.1 MB more
    (10,600 samples of 24 coils and a time)."""
    import tracemalloc
    import warnings

    from magfilter.estimators.ukf import HISTORY_SLACK

    shot, t, v = _long_record(3000, 12000)
    tr = Tracker(shot.coils, noise_std=shot.noise_std, history=1024)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for a in range(0, 2048, 64):                    # the pre-trigger's analysis, numba's kernels loaded
            tr.step_block(t[a:a + 64], v[a:a + 64])
        tracemalloc.start()
        try:
            for a in range(2048, 6016, 64):
                tr.step_block(t[a:a + 64], v[a:a + 64])
            before = tracemalloc.get_traced_memory()[0]
            for a in range(6016, t.size, 64):
                tr.step_block(t[a:a + 64], v[a:a + 64])
            after = tracemalloc.get_traced_memory()[0]
        finally:
            tracemalloc.stop()
    assert tr.running and tr.samples == t.size
    assert after - before < 60_000, after - before
    assert tr.samples - tr.oldest <= 1024 + HISTORY_SLACK


def test_a_reseed_after_samples_left_the_ring():
    """A re-seed once the ring has let samples go (history 1024: at the
    divergence, samples before 2676 are gone; the pre-trigger's too): the
    estimates before it are those of a Tracker holding every sample (to the
    bit: the running filter reads no history), the re-seed is made at the
    same sample with the whole record's masks (the clipped run long gone
    from the ring is still counted: the whitening's state kept), and
    :meth:`Tracker.step_block` still equals :meth:`Tracker.step` to the bit."""
    import warnings

    from magfilter.estimators.ukf import Estimates

    shot, t, v = _long_record(3000, 400)
    c = len(shot.coils)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        full = Tracker(shot.coils, noise_std=shot.noise_std)
        ref = full.step_block(t, v)
        one = Tracker(shot.coils, noise_std=shot.noise_std, history=1024)
        got = Estimates.join([Estimates.of(one.step(a, b), c) for a, b in zip(t, v)], c)
        blk = Tracker(shot.coils, noise_std=shot.noise_std, history=1024)
        rng = np.random.default_rng(4)
        cuts = np.cumsum(rng.integers(1, 90, t.size))
        cuts = np.concatenate([[0], cuts[cuts < t.size], [t.size]])
        got_blk = Estimates.join([blk.step_block(t[a:b], v[a:b]) for a, b in itertools.pairwise(cuts)], c)
    assert full.recoveries == one.recoveries == blk.recoveries == [3873] and one.oldest == blk.oldest == 2676
    assert int(full.meas.clipped.sum()) == int(one.meas.clipped.sum()) == int(blk.meas.clipped.sum()) >= 3
    for f in ("time", "state", "covariance", "valid", "nis", "channels_used", "index", "rejected"):
        a, b = getattr(got, f), getattr(got_blk, f)
        assert a.shape == b.shape and np.array_equal(a, b, equal_nan=f not in ("valid", "rejected")), f
    before = np.flatnonzero(ref.index < 3873)
    assert before.size > 150 and np.array_equal(ref.index[before], got.index[before])
    assert np.array_equal(ref.state[before], got.state[before])
    assert np.array_equal(ref.covariance[before], got.covariance[before])
    after = got.index >= 3873
    assert after.sum() > 1000 and got.valid[after].all() and np.isfinite(got.state[after]).all()


def test_stream_stats_hold_the_latest_latencies_only():
    """Past ``keep`` messages the stats let the older half go: the counts are
    of every message, the latencies held the latest ones, in order."""
    from magfilter.stream import StreamStats

    st = StreamStats(keep=100)
    lat = np.arange(1000) * 1e-6
    for a in range(0, 1000, 7):
        st.record(lat[a:a + 7], np.ones(lat[a:a + 7].size, bool))
    held = st.latencies
    assert st.messages == 1000 and held.size <= 100 and st.released == 1000 - held.size
    assert np.array_equal(held, lat[1000 - held.size:]) and held.size >= 40
    assert "of the last" in st.summary()


def test_a_long_stream_with_a_reseed_publishes_every_sample_with_its_latency():
    """The stream over the long record (a re-seed after the ring let samples
    go, history 1024, and the stream's arrivals with them): every sample's
    messages, each with the latency from its own sample's arrival (the
    arrivals stamped 10 ms apart in the past, so that a message given
    another sample's arrival is off by far more than the stream's wall
    time), and the last message of each sample is the Tracker's own
    estimate.  (The batch start's re-seed publishes its last sample only,
    so no backlog here reaches back past the arrivals let go.)"""
    import time as _time
    import warnings

    from magfilter.stream import run_stream

    shot, t, v = _long_record(3000, 2000)
    lines = []
    w0 = _time.perf_counter()
    ago = (t.size - np.arange(t.size)) * 0.01             # sample k arrived this long before w0
    frames = ((t[a:a + 64], v[a:a + 64], w0 - ago[a:a + 64]) for a in range(0, t.size, 64))
    tr = Tracker(shot.coils, noise_std=shot.noise_std, history=1024)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        st = run_stream(shot.coils, frames, lines.append, tracker=tr)
    wall = _time.perf_counter() - w0
    msgs = [json.loads(ln) for ln in lines]
    assert st.samples == t.size and st.messages == len(msgs) >= t.size and tr.recoveries == [3873]
    final = last_by_time(msgs)
    assert sorted(final) == sorted(t.tolist())
    idx = {x: k for k, x in enumerate(t.tolist())}
    own = np.array([m["latency_s"] - ago[idx[m["t"]]] for m in msgs])   # from w0 to the message's formatting
    assert own.min() >= 0 and own.max() <= wall
    ref = Tracker(shot.coils, noise_std=shot.noise_std, history=1024)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        est = ref.step_block(t, v)
    last = {int(k): j for j, k in enumerate(est.index)}
    ks = np.array(sorted(last))
    x = np.array([final[t[k]]["state"] for k in ks])
    assert np.max(np.abs(x - est.state[[last[k] for k in ks]])) == 0.0


class _Republishing:
    """A stand-in for a running Tracker: holds its last 1000 samples, and
    each time the stream passes a multiple of 640 samples publishes the 600
    before the block again (a re-seed's backlog) with the block's own."""

    running = True

    def __init__(self, times: np.ndarray, c: int):
        self.samples, self.times, self.c = 0, times, c

    @property
    def oldest(self) -> int:
        return max(self.samples - 1000, 0)

    def wait_block(self, times, voltages) -> int:
        return 0

    def step_block(self, times, voltages):
        from magfilter.estimators.ukf import Estimates

        k0, m = self.samples, len(times)
        self.samples += m
        idx = np.arange(k0, k0 + m)
        if k0 >= 600 and k0 // 640 != (k0 + m) // 640:
            idx = np.r_[np.arange(k0 - 600, k0), idx]
        n = idx.size
        return Estimates(self.times[idx], np.zeros((n, 12)), np.tile(np.eye(12), (n, 1, 1)), np.ones(n, bool),
                         np.zeros(n), np.full(n, self.c), idx, np.zeros((n, self.c), bool))


def test_a_backlog_gets_its_own_samples_arrivals_after_older_ones_were_let_go():
    """The stream keeps the arrivals of the samples its tracker holds only
    (8,000 samples, a tracker holding 1,000); backlogs reaching 600 samples
    back (past the arrivals let go at samples 4,050 and 7,100) are still published with their own samples' arrivals (stamped 10
    ms apart, so that another sample's arrival would be off by far more
    than the stream's wall time)."""
    import time as _time

    from magfilter.stream import run_stream

    n, c = 8000, 3
    t = np.arange(n) * 1e-5
    w0 = _time.perf_counter()
    ago = (n - np.arange(n)) * 0.01
    frames = ((t[a:a + 50], np.zeros((t[a:a + 50].size, c)), w0 - ago[a:a + 50]) for a in range(0, n, 50))
    lines = []
    st = run_stream(np.zeros(c), frames, lines.append, tracker=_Republishing(t, c))   # (only len(coils) is read)
    wall = _time.perf_counter() - w0
    msgs = [json.loads(ln) for ln in lines]
    k = np.round(np.array([m["t"] for m in msgs]) / 1e-5).astype(int)
    assert st.samples == n and len(msgs) == st.messages > n + 10 * 600
    own = np.array([m["latency_s"] for m in msgs]) - ago[k]
    assert own.min() >= 0 and own.max() <= wall


def test_compiled_lines_write_a_word_past_their_end_at_most():
    """The formatter stores 8 bytes a word (``ndjson._word``), up to 7 past
    a piece's end: the longest lines (26 negative numbers of 17 digits and
    three-digit exponents) stay 8 bytes inside ``LINE_BYTES`` each, and
    nothing past the last line's end plus 7 bytes is written."""
    from magfilter.ndjson import LINE_BYTES, POW_HI, POW_LO, lines

    n = 5
    x = np.full((n, 12), -1.2345678901234567e-123)
    cov = np.zeros((n, 12, 12))
    cov[:, np.arange(12), np.arange(12)] = 1.5241578753238837e-246   # std 1.2345678901234567e-123
    t = np.full(n, -1.2345678901234567e-123)
    out = np.full(n * LINE_BYTES, 0xAB, np.uint8)
    ends, ok = np.empty(n, np.int64), np.empty(n, bool)
    nb = lines(t, x, cov, np.ones(n, bool), np.zeros(n, bool), t, out, ends, ok, POW_HI, POW_LO)
    assert ok.all() and nb == ends[-1]
    assert np.diff(np.r_[0, ends]).max() <= LINE_BYTES - 8
    assert json.loads(out[:ends[0]].tobytes())["std"][0] == np.sqrt(cov[0, 0, 0])
    assert (out[nb + 7:] == 0xAB).all()


def test_compiled_lines_on_hostile_numbers():
    """Powers of ten and their neighbours over the whole range, the plain
    notation's edges (1e-4, 1e16), integers, -0.0, NaN and infinities in
    every field (also ``t`` and ``latency_s``), variances of -0.0, NaN and
    inf, waiting rows: each line parses to what ``json.dumps`` of the same
    fields gives (``str`` equal: -0.0, null), the numbers outside the
    compiled range through ``json.dumps``."""
    from magfilter.stream import _Lines, message

    pool = [np.nan, np.inf, -np.inf, 0.0, -0.0, 1e-300, 5e-324, 1.7976931348623157e308, 1e280, 1e-280,
            np.nextafter(1e-280, 0.0), np.nextafter(1e280, 0.0), 0.1, 0.5, 1.0, 123.0, 1e15, 1e16, 1e17,
            9999999999999998.0, 1e-4, 1e-5, 99999999999999990.0, 2.0 ** 53, 1 / 3]
    for k in range(-280, 280, 7):
        x = 10.0 ** k
        pool += [x, np.nextafter(x, 0.0), np.nextafter(x, np.inf), 9.999999999999999 * x]
    pool = np.array(pool)
    rng = np.random.default_rng(11)
    n = 300
    pick = rng.integers(0, pool.size, (n, 26)) * np.array([1, -1])[rng.integers(0, 2, (n, 26))]
    vals = pool[np.abs(pick)] * np.sign(pick + 0.5)
    cov = np.zeros((n, 12, 12))
    cov[:, np.arange(12), np.arange(12)] = vals[:, 14:]
    cov[rng.random((n, 12, 12)) < 0.05] = -0.0
    has = rng.random(n) < 0.9
    valid = rng.random(n) < 0.5
    buf, ends, ok = _Lines().format(vals[:, 0], vals[:, 2:14], cov, has, valid, vals[:, 1])
    text = buf.tobytes().decode().splitlines()
    assert len(text) == n and ends[-1] == buf.size and 0 < ok.sum() < n
    for i, ln in enumerate(text):
        ref = message(vals[i, 0], vals[i, 2:14] if has[i] else None, cov[i], valid[i], vals[i, 1])
        assert str(json.loads(ln)) == str(json.loads(ref)), (i, ln, ref)


def _stream_in_process(shot, every: int, pub, sizes=(1, 37, 64, 5, 130)) -> None:
    """The shot through :func:`run_stream` into ``pub`` in blocks of varied
    sizes, arrivals at the sample times and a clock that always reads 1 s
    (every ``latency_s`` is ``1 - t``: runs comparable byte for byte)."""
    import types

    from magfilter import stream

    blocks, a = [], 0
    for size in itertools.cycle(sizes):
        if a >= shot.n_samples:
            break
        b = min(a + size, shot.n_samples)
        blocks.append((shot.time[a:b], shot.voltage[a:b], shot.time[a:b]))
        a = b
    real = stream.time
    stream.time = types.SimpleNamespace(perf_counter=lambda: 1.0)
    try:
        stream.run_stream(shot.coils, blocks, pub, every, None, shot.noise_std)
    finally:
        stream.time = real
        pub.close()


_INPROC = itertools.count()


def _zmq_messages(shot, every: int, batch: bool, name: str) -> list[bytes]:
    """Every ZeroMQ message of an in-process stream (an inproc PUB, read after
    the stream: the queues are unbounded), up to the empty end message."""
    zmq = pytest.importorskip("zmq")
    from magfilter.stream import Publisher

    name = f"magfilter-test-{name}-{next(_INPROC)}"             # an endpoint of its own, however often run

    pub = Publisher(f"inproc://{name}", 0.0, batch=batch)
    sink = zmq.Context.instance().socket(zmq.SUB)
    sink.setsockopt(zmq.RCVHWM, 0)
    sink.setsockopt(zmq.SUBSCRIBE, b"")
    sink.connect(f"inproc://{name}")
    try:
        assert pub.sock.poll(10000), "the subscriber never subscribed"
        pub.sock.recv()
        _stream_in_process(shot, every, pub)
        got = []
        while True:
            assert sink.poll(10000), "the stream's end message never came"
            m = sink.recv()
            if not m:
                return got
            got.append(m)
    finally:
        sink.close(linger=0)


@pytest.mark.parametrize("every", [1, 7])
def test_batched_zeromq_messages_hold_the_lines_of_one_message_a_line(shot_file, capsysbinary, every):
    """``Publisher(batch=True)``: a block's lines in one message, each ending
    in a newline; split on newlines they are the per-line messages, in order,
    and their bytes are what standard output gets (with or without batch)."""
    shot, _ = shot_file
    single = _zmq_messages(shot, every, False, f"single{every}")
    batched = _zmq_messages(shot, every, True, f"batched{every}")
    from magfilter.stream import Publisher

    capsysbinary.readouterr()
    _stream_in_process(shot, every, Publisher("-"))
    plain = capsysbinary.readouterr().out
    _stream_in_process(shot, every, Publisher("-", batch=True))
    assert capsysbinary.readouterr().out == plain              # stdout: the same bytes with batch
    assert all(b"\n" not in m for m in single)
    assert all(m.endswith(b"\n") for m in batched)             # every line ends in its newline
    assert b"".join(batched) == plain == b"".join(m + b"\n" for m in single)
    split = [ln for m in batched for ln in m.split(b"\n")[:-1]]
    assert split == single                                     # none dropped, none merged, same order
    assert 1 < len(batched) < len(single)                      # blocks of several lines
    msgs = [json.loads(m) for m in split]
    assert all(set(m) == FIELDS for m in msgs)
    idx = {t: k for k, t in enumerate(shot.time)}
    assert {idx[m["t"]] % every for m in msgs} == {0}
    final = last_by_time(msgs)
    assert len(final) == len(range(0, shot.n_samples, every)) and any(m["valid"] for m in final.values())


def test_batch_from_the_command_line(shot_file, capsysbinary):
    """``magfilter stream --batch`` over ZeroMQ (``--every 7``): the messages
    split on newlines are the lines an in-process stream in the CLI's
    blocks of 64 writes to standard output (but for the latency), byte for
    byte.  (Under the full suite with two workers they differed from the
    filter's start on in 3 of about 8 runs while the kernels were compiled
    with fastmath: a process that compiled them and one that loaded them from
    numba's cache ran different code; see
    :func:`test_no_kernel_compiles_with_fastmath`.)"""
    zmq = pytest.importorskip("zmq")
    from magfilter.stream import Publisher

    shot, path = shot_file

    def fields(line: bytes) -> dict:
        m = json.loads(line)
        assert set(m) == FIELDS
        del m["latency_s"]
        return m

    capsysbinary.readouterr()
    _stream_in_process(shot, 7, Publisher("-"), sizes=(64,))
    want = [fields(ln) for ln in capsysbinary.readouterr().out.splitlines()]
    ctx = zmq.Context.instance()
    sink = ctx.socket(zmq.SUB)
    sink.setsockopt(zmq.SUBSCRIBE, b"")
    sink.setsockopt(zmq.RCVHWM, 0)
    proc = subprocess.Popen([sys.executable, "-m", "magfilter", "stream", str(path), "--every", "7", "--batch",
                             "--publish", "tcp://127.0.0.1:0", "--wait-subscriber", "60"],
                            stderr=subprocess.PIPE)
    got = []
    try:
        sink.connect(published_endpoint(proc))
        got = until_end(sink, proc)
        assert proc.wait(120) == 0
    finally:
        proc.kill()
        sink.close(linger=0)
    assert got and all(m.endswith(b"\n") for m in got)
    lines = [ln for m in got for ln in m.split(b"\n")[:-1]]
    assert len(got) < len(lines)
    assert [fields(ln) for ln in lines] == want


def test_no_kernel_compiles_with_fastmath():
    """Two processes give the same track for the same file and config: no
    compiled kernel of the package uses fastmath.  With fastmath a kernel's
    machine code depended on how it was compiled (its callees compiled in
    the same process or loaded from numba's on-disk cache, inlined and
    re-optimised with reassociation and contraction), and the cache keeps
    whichever process wrote last: on the stream test's shot the estimate at
    the filter's start (t = 0.00693 s, x) was -0.5330396188175496 compiled
    afresh, ...5437 loaded from the cache, ...5432 with the callers compiled
    over cached callees; without fastmath all three are the same to the
    byte (the CLI test above failed this way under the full suite)."""
    import importlib
    import pkgutil

    from numba.core.dispatcher import Dispatcher

    import magfilter

    kernels = {}
    for info in pkgutil.walk_packages(magfilter.__path__, "magfilter."):
        if info.name.endswith("__main__"):   # the command line: runs on import
            continue
        try:
            mod = importlib.import_module(info.name)
        except ModuleNotFoundError as err:     # an optional dependency absent: its module has no kernel
            if (err.name or "").split(".")[0] == "magfilter":
                raise
            continue
        for name, obj in vars(mod).items():
            if isinstance(obj, Dispatcher) and obj.py_func.__module__ == mod.__name__:
                kernels[f"{mod.__name__}.{name}"] = obj.targetoptions.get("fastmath")
    assert len(kernels) > 40 and "magfilter.estimators.ukf.causal_block" in kernels
    assert {k: v for k, v in kernels.items() if v} == {}


def test_step_block_takes_a_chunk_again_only_once_nothing_holds_it(monkeypatch):
    """:meth:`Tracker.step_block`'s output rows come out of blocks; the chunk
    before the current one is taken again only where no estimate handed out
    of it is held: the first twelve running blocks, kept, are
    unchanged at the end (a chunk taken again while held would overwrite
    them), and after them, where nothing is kept, a block's rows lie
    in a chunk used before."""
    import weakref

    from magfilter.estimators import ukf

    monkeypatch.setattr(ukf, "ROWS", 64)                 # many chunks over a short record
    shot = small_shot("straight_yaw", noise=0.01, seed=2)
    tr = Tracker(shot.coils, noise_std=shot.noise_std)
    held, seen, again, blocks = [], [], 0, 0
    for a in range(0, shot.n_samples, 16):
        e = tr.step_block(shot.time[a:a + 16], shot.voltage[a:a + 16])
        if not tr.running or len(e) != 16 or e.covariance.base is None:
            continue
        base = e.covariance.base
        blocks += 1
        if blocks <= 12:
            held.append((e, e.state.copy(), e.covariance.copy(), e.nis.copy(), e.rejected.copy()))
        else:
            again += any(w() is base for w in seen)
            seen.append(weakref.ref(base))
        del base
    assert len(held) == 12 and blocks - len(held) > 12
    for e, x, p, nis, rej in held:
        assert np.array_equal(e.state, x) and np.array_equal(e.covariance, p)
        assert np.array_equal(e.nis, nis, equal_nan=True) and np.array_equal(e.rejected, rej) and e.valid.all()
    assert again > 0


def test_chunk_reuse_trusts_reference_counts_only_where_they_tell_held_from_free(monkeypatch):
    """The chunks' reuse reads reference counts against the count measured at
    start-up (``ukf.FREE_REFS``, :func:`ukf._free_refs`): here it is the count
    of an array only its tuple holds, one more per view; and the measurement
    gives None (no chunk is taken again) where ``sys.getrefcount`` counts
    otherwise: every array alike, or a held array as a free one (the
    under-count that would hand out rows still held); a count shifted alike
    for all is still told apart."""
    import sys

    from magfilter.estimators import ukf

    held = (np.empty(3), np.empty(3))
    assert ukf.FREE_REFS is not None and ukf._refs(held) == [ukf.FREE_REFS] * 2
    view = held[1][1:]
    assert ukf._refs(held) == [ukf.FREE_REFS, ukf.FREE_REFS + 1]
    del view
    real = sys.getrefcount
    monkeypatch.setattr(sys, "getrefcount", lambda a: 2)
    assert ukf._free_refs() is None
    monkeypatch.setattr(sys, "getrefcount", lambda a: real(a) - 1)
    free = ukf._free_refs()
    assert free is not None
    monkeypatch.setattr(sys, "getrefcount", lambda a: min(real(a) - 1, free))
    assert ukf._free_refs() is None
