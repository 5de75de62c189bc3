"""Shared fixtures: small simulated shots, the contract checker, the CLI."""

from __future__ import annotations

import copy
import dataclasses
import os
import subprocess
import sys
import warnings
from pathlib import Path

# One BLAS thread per test process, set before numpy and scipy load OpenBLAS
# (and inherited by the command lines the tests start): the suite runs one
# process per core (pytest -n 2 on 2 cores), and OpenBLAS's own threads on
# top of that oversubscribe the cores; measured under load (5 on 2 cores),
# test_polynomial_noise_free_on_a_smooth_shot 13.8 s -> 2.0 s, its 9000 x 90
# SVDs 10x slower with two threads.  A value set by the caller is kept.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from magfilter.scenario import load_scenario, simulate  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
SHARED = ROOT.parent / "shared"
CHECKER = SHARED / "tools" / "check_files.py"
SCENARIOS = ("straight_yaw", "complex_manoeuvre", "sand_target", "tumbling")
LAYOUTS = ("six", "eight", "ten", "twelve")


@pytest.fixture(scope="session")
def checker():
    """Run ../shared/tools/check_files.py; skips where ../shared is absent."""
    if not CHECKER.exists():
        pytest.skip("../shared/tools/check_files.py is not here (a user's clone has no ../shared)")

    def run(*paths, physics=False):
        args = [sys.executable, str(CHECKER), *map(str, paths)] + (["--physics"] if physics else [])
        return subprocess.run(args, capture_output=True, text=True, timeout=120)

    return run


def run_cli(*args, timeout=600):
    """The command line as a user runs it, in a fresh interpreter."""
    return subprocess.run([sys.executable, "-m", "magfilter", *map(str, args)], capture_output=True,
                          text=True, timeout=timeout)


def refused(*args) -> str:
    """Run the command line expecting bad input: exit 2, one line on stderr,
    no traceback.  Returns the line."""
    out = run_cli(*args)
    assert out.returncode == 2, (out.returncode, out.stderr)
    lines = [ln for ln in out.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in out.stderr, out.stderr
    return lines[0]


def small_shot(name: str, noise: float | None = None, rate: float | None = None, seed: int | None = None):
    """A built-in scenario, optionally at a lower sampling rate (fast tests)."""
    sc = load_scenario(name)
    if rate is not None:
        sc = dataclasses.replace(sc, sample_rate=rate)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return simulate(sc, noise=noise, seed=seed)


@pytest.fixture(scope="session")
def sand_shot():
    """``small_shot("sand_target", noise=0.001)``, simulated once a test process (tests/test_ukf.py,
    tests/test_baselines.py share it): read, never changed, by the tests that take it (a test that alters a
    shot simulates its own)."""
    return small_shot("sand_target", noise=0.001)


SHARED_TRACK_DICTS = ("info", "events", "angles", "angles_std", "mechanics")
"""The :class:`~magfilter.data.Track` fields :func:`sand_track` copies for each caller."""


@pytest.fixture(scope="session")
def sand_track(sand_shot):
    """``sand_track(method)``: ``run_method(sand_shot, method)`` at the defaults, run once a test process on
    its first use and kept (the same track several tests scored, each running it again); its arrays are
    read-only, so a test that would change a track another test reads fails instead, and each call hands
    out its own copy of the track's dicts (``info``, ``events``, ``angles``, ``angles_std``,
    ``mechanics``: a test that changes one changes only its own)."""
    from magfilter.estimators import run_method

    tracks = {}

    def track(method: str):
        if method not in tracks:
            tr = run_method(sand_shot, method)
            for a in (tr.time, tr.state, tr.covariance, tr.valid, tr.acceleration, tr.acceleration_std):
                if a is not None:
                    a.setflags(write=False)
            tracks[method] = tr
        tr = tracks[method]
        return dataclasses.replace(tr, **{f: copy.deepcopy(getattr(tr, f)) for f in SHARED_TRACK_DICTS})

    return track


def sand_stop_shot(seed: int, after: int = 800):
    """sand_stop on the eight-sensor layout at 1 % noise, the record cut
    ``after`` samples after the true stop (short runs); returns the shot, the
    scenario and the stop's sample."""
    from magfilter.layouts import load_layout

    sc = load_scenario("sand_stop")
    shot = simulate(sc, load_layout("eight"), noise=0.01, seed=seed)
    speed = np.linalg.norm(shot.truth[:, 3:6], axis=1)
    stop = int(np.flatnonzero((speed == 0) & (shot.truth[:, 0] > sc.entry_x))[0])
    n = stop + after
    cut = dataclasses.replace(shot, time=shot.time[:n], voltage=shot.voltage[:n], truth=shot.truth[:n])
    return cut, sc, stop


SEED16_TRUTH = Path(__file__).parent / "data" / "process_model_seed16_truth.npz"


def seed16_far_shot():
    """``benchmarks/ukf_updates.py``'s process-model shot, 1 % noise, record
    from 3.5 m, seed 16 (its motion stored: the process draw depends on the
    LAPACK build; the noise draw does not): eight sensors, 50 kHz, a point
    dipole, the straight noise-free approach before the process-model part;
    the source test's score exceeds chi^2's 0.999 quantile on it."""
    from magfilter.data import Shot
    from magfilter.layouts import load_layout
    from magfilter.models import transition
    from magfilter.physics import coil_voltages

    rate = 5e4
    coils = load_layout("eight")
    x = np.load(SEED16_TRUTH)["truth"]
    n_pre = int(round((3.5 - 0.7) / 300.0 * rate))
    pre = np.array([transition(-(n_pre - k) / rate) @ x[0] for k in range(n_pre)])
    truth = np.vstack([pre, x])
    clean = coil_voltages(truth, coils.position, coils.axis, coils.sensitivity)
    sigma = 0.01 * float(np.max(np.ptp(clean, axis=0)))
    volt = clean + sigma * np.random.default_rng(10_016).standard_normal(clean.shape)
    return Shot(np.arange(truth.shape[0]) / rate, volt, coils, 1.0, None, None, np.full(len(coils), sigma), truth,
                source="process-model-16-far", attrs={}, prior=None)


@pytest.fixture(scope="session")
def seed16_graph():
    """The graph at its defaults on :func:`seed16_far_shot` (its source test's
    bootstrap null runs: ~5-10 s), shared by the source-choice tests; returns
    the shot and the track."""
    from magfilter.estimators import run_method

    shot = seed16_far_shot()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return shot, run_method(shot, "graph", {"seed": {"workers": 1}})


def inside_box(shot, margin=0.0):
    """Samples whose true position is inside the coils' bounding box."""
    pos = shot.coils.position
    lo, hi = pos.min(axis=0) - margin, pos.max(axis=0) + margin
    return np.all((shot.truth[:, :3] >= lo) & (shot.truth[:, :3] <= hi), axis=1)


def position_rmse(track, shot, mask):
    ok = mask & track.valid
    e = track.state[ok, :3] - shot.truth[ok, :3]
    return float(np.sqrt(np.mean(np.sum(e ** 2, axis=1)))), int(ok.sum())


def sand_target_late_true_offsets():
    """sand_target started 0.7 m out without a pre-trigger, 1 % noise
    (hard_records' late start, seed 0), and its channels with the true
    offsets (zero) as a first pass's (the graph's first pass left out for
    speed): the last sample some channel sees over ``trajectory.STRONG`` deviations
    is inside the array (the signal's cut).  Returns the shot and channels."""
    from magfilter.config import as_config
    from magfilter.health import channels_of

    sc = dataclasses.replace(load_scenario("sand_target"), start_distance=0.7, pretrigger=0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        shot = simulate(sc, noise=0.01, seed=sc.seed)
        ch = channels_of(shot, as_config({"seed": {"workers": 1}}))
    ch = dataclasses.replace(ch, offset=np.zeros_like(ch.noise), offset_kind="first pass",
                             offset_source="first pass (the true offsets)")
    return shot, ch


LATE_K0 = 143
"""Where the causal batch start starts on :func:`late_shot`'s record (straight_yaw late)."""
LATE_SIG = 0.1
""":func:`late_start`'s offsets' std, noise deviations."""


@pytest.fixture(scope="session")
def late_shot():
    """straight_yaw late (0.7 m before the first plane, no pre-trigger), per-coil offsets, 0.1 % noise,
    and its channels (tests/test_start_check.py, tests/test_causal_start_check.py; simulated once)."""
    from magfilter.preprocess import analyse_channels

    sc = dataclasses.replace(load_scenario("straight_yaw"), start_distance=0.7, pretrigger=0, offsets=0.002)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        shot = simulate(sc, noise=0.001, seed=sc.seed)
        ch = analyse_channels(shot)
    return shot, ch


def late_start(shot, ch, error: np.ndarray):
    """A batch start at ``LATE_K0`` on :func:`late_shot`'s record: the true state, its offsets the
    simulated ones plus ``error`` (noise deviations), their covariance ``LATE_SIG**2`` (uncorrelated with
    the state).  Returns the channels with those offsets, the start ``(k0, x0, p0)``, the start's info
    and the offsets-as-states prior ``(y0, pa0)``."""
    from magfilter.estimators import offset_states

    c = len(shot.coils)
    noise = np.asarray(shot.noise_std, float)
    off = np.asarray(shot.attrs["fault_offsets_V"], float) + error * noise
    fch = dataclasses.replace(ch, noise=noise).with_offsets(off, LATE_SIG * noise, "batch start", "test")
    sd = np.r_[[1e-3] * 3, [1.0] * 3, [0.02] * 3, [2.0] * 3]
    init = (LATE_K0, shot.truth[LATE_K0].copy(), np.diag(sd ** 2))
    info = {"init_offsets_cov": LATE_SIG ** 2 * np.eye(c), "init_offsets_response": np.zeros((12, c))}
    y0, pa0 = offset_states.offset_states_prior(fch, info, init, 10.0)
    return fch, init, info, y0, pa0


def late_figures(shot, x: np.ndarray, p: np.ndarray, after: int = LATE_K0) -> tuple[float, float]:
    """Position RMSE (m) and 95 % coverage of the track ``(x, p)`` over the samples inside the array from
    ``after`` on (tests/test_start_check.py, tests/test_causal_start_check.py)."""
    from scipy.stats import chi2

    lo, hi = shot.coils.position.min(axis=0), shot.coils.position.max(axis=0)
    ks = np.flatnonzero(np.all((shot.truth[:, :3] >= lo) & (shot.truth[:, :3] <= hi), axis=1))
    ks = ks[ks >= after]
    e = x[ks, :3] - shot.truth[ks, :3]
    nees = np.einsum("ni,nij,nj->n", e, np.linalg.inv(p[ks, :3, :3]), e)
    return float(np.sqrt(np.mean(np.sum(e ** 2, axis=1)))), float(np.mean(nees < chi2.ppf(0.95, 3)))


def spy_chains(monkeypatch) -> list:
    """The chains handed to :func:`magfilter.mechanics.attach` from now on
    (the estimators import it when they attach), appended to the list returned."""
    from magfilter import mechanics

    chains, attach = [], mechanics.attach

    def spy(track, shot, chain, *args, **kwargs):
        chains.append(chain)
        return attach(track, shot, chain, *args, **kwargs)

    monkeypatch.setattr(mechanics, "attach", spy)
    return chains


def joint_correlation_min_eigenvalue(chain, i: int, j: int) -> float:
    """The least eigenvalue of the correlation matrix of the joint (x_i, x_j)
    (i < j) a mechanics chain gives: negative where it is no covariance."""
    from magfilter.mechanics import _cross_cov

    c = _cross_cov(chain, i, j)
    joint = np.block([[chain.p[i], c], [c.T, chain.p[j]]])
    d = np.sqrt(np.diag(joint))
    return float(np.linalg.eigvalsh(0.5 * (joint + joint.T) / np.outer(d, d)).min())


def pytest_sessionfinish(session, exitstatus):
    """A run that collected no test is a failure, not pytest's exit 5."""
    if exitstatus == 5:
        session.exitstatus = 1
