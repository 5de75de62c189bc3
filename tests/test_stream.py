"""``magfilter stream``: the contract's NDJSON fields, one message per sample,
estimates equal to the filter's batch kernel, frames from stdin and ZeroMQ."""

from __future__ import annotations

import json
import subprocess
import sys
import threading

import numpy as np
import pytest
from conftest import refused, run_cli, small_shot

from magfilter.config import load_config
from magfilter.estimators.ukf import Observations, Tracker, run_filter, track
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


def test_streamed_estimates_equal_the_filter_kernel_from_the_trackers_start(shot_file):
    """The stream is the Tracker step by step, which must equal one batch
    pass of the filter kernel from the Tracker's own seed (1e-9 of the std)."""
    shot, path = shot_file
    out = run_cli("stream", path, "--publish", "-")
    final = last_by_time(messages(out.stdout))
    ref = Tracker(shot.coils, noise_std=shot.noise_std)
    for t, v in zip(shot.time, shot.voltage):
        ref.step(t, v)
    cfg, u = ref.cfg, ref.cfg.ukf
    run = run_filter(shot, cfg.model.q_accel, cfg.model.q_dipole, ref.init, ref._ch,
                     u.alpha, u.beta, u.kappa, u.gate)
    ks = [k for k, t in enumerate(shot.time) if final[t]["valid"]]
    assert ks[0] == ref.init[0]
    x = np.array([final[shot.time[k]]["state"] for k in ks])
    s = np.array([final[shot.time[k]]["std"] for k in ks])
    sd = np.sqrt(np.einsum("nii->ni", run.p[ks]))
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


def test_frames_and_estimates_over_zeromq(shot_file):
    zmq = pytest.importorskip("zmq")
    shot, _ = shot_file
    n = 400
    ctx = zmq.Context.instance()
    src = ctx.socket(zmq.XPUB)
    src_port = src.bind_to_random_port("tcp://127.0.0.1")
    sink = ctx.socket(zmq.SUB)
    sink.setsockopt(zmq.SUBSCRIBE, b"")
    probe = ctx.socket(zmq.PUB)                      # find a free port for the stream's publisher
    pub_port = probe.bind_to_random_port("tcp://127.0.0.1")
    probe.close(linger=0)
    proc = subprocess.Popen([sys.executable, "-m", "magfilter", "stream", "--subscribe",
                             f"tcp://127.0.0.1:{src_port}", "--layout", "eight", "--sample-rate",
                             str(shot.sample_rate), "--publish", f"tcp://127.0.0.1:{pub_port}",
                             "--wait-subscriber", "60"], stderr=subprocess.PIPE)
    try:
        sink.connect(f"tcp://127.0.0.1:{pub_port}")
        assert src.poll(60000), "the stream never subscribed"
        src.recv()
        got = []

        def collect():
            while sink.poll(60000):
                m = sink.recv()
                if not m:
                    return
                got.append(json.loads(m))

        th = threading.Thread(target=collect)
        th.start()
        v = shot.voltage[:n].astype("<f4")
        for i in range(0, n, 50):                   # several frames per message
            src.send(v[i:i + 50].tobytes())
        src.send(b"")
        th.join(120)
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
