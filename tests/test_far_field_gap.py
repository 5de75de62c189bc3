"""The far field predicted in a pre-trigger window from a start long after
it carries the process noise of that gap (issue 12, "no lost tracks"):
process-model late 1 % seed 3, where the constant-velocity carry-back over
3.6 ms took the offsets 12.5 noise deviations off with a std of 6, called
the window "held" and set off a first pass whose offsets made fixedlag
publish 20 mm at coverage 0.00 (benchmarks/results/bound_gap.md, session 16)."""

import dataclasses

import numpy as np
import pytest

from magfilter.campaign import PM_P0, PM_X0
from magfilter.config import ModelConfig, load_config
from magfilter.health import channels_of
from magfilter.layouts import load_layout
from magfilter.preprocess import FAR_FIELD_HELD, far_field_held, far_field_known, far_field_offsets
from magfilter.scenario import simulate_process_model

RATE = 5e4


@pytest.fixture(scope="module")
def late_weak():
    """bound_many.py's late (0.7 m) 1 % trajectory seed 3, its noise draw 1
    (ukf_updates.make_shot, ukf_draws.draws), the truth-started state at the
    sample its batch start took (194) and a start covariance of that size."""
    coils = load_layout("eight")
    x0 = PM_X0.copy()
    x0[0] = -0.7
    n = int(round(1.3 / x0[3] * RATE))
    m = ModelConfig()
    shot = simulate_process_model(coils, np.arange(n) / RATE, x0, PM_P0, m.q_accel, m.q_dipole, 0.0, 3)
    sigma = 0.01 * float(np.max(np.ptp(shot.voltage, axis=0)))
    noisy = shot.voltage + sigma * np.random.default_rng(556).standard_normal(shot.voltage.shape)
    shot = dataclasses.replace(shot, voltage=noisy, noise_std=np.full(len(coils), sigma), prior=None)
    ch = channels_of(shot, load_config(overrides={"seed": {"workers": 1}}))
    k0 = 194
    p0 = np.diag(np.r_[[3e-3 ** 2] * 3, [3.0 ** 2] * 3, [0.05 ** 2] * 3, [50.0 ** 2] * 3])
    return shot, ch, k0, p0, (m.q_accel, m.q_dipole)


def test_the_far_field_std_carries_the_gap_process_noise(late_weak):
    shot, ch, k0, p0, q = late_weak
    assert ch.offset_kind == "pretrigger" and ch.n_pretrigger < k0 - 100     # a long gap
    old = far_field_offsets(shot, ch, k0, shot.truth[k0], p0)
    new = far_field_offsets(shot, ch, k0, shot.truth[k0], p0, q)
    np.testing.assert_array_equal(new.offset, old.offset)          # the same correction ...
    assert np.all(new.offset_std >= old.offset_std)                 # ... with the gap's error added
    # the true offsets are 0: the corrected ones' error against their std, jointly (chi2, 24 channels)
    chi2_new = float(np.sum((new.offset / new.offset_std) ** 2))
    chi2_old = float(np.sum((old.offset / old.offset_std) ** 2))
    assert chi2_new < 51.2 < chi2_old                                # 99.9 % point of chi2_24
    # the raw pre-trigger mean is the better estimate here: the prediction is not known to be there
    assert far_field_held(new) > FAR_FIELD_HELD >= far_field_known(new)


def test_a_window_far_from_the_start_sets_off_no_first_pass(late_weak):
    # first_pass_offsets judges the window from the filters' start with the gap's
    # process noise: the far field it predicts is not known to be there, the
    # pre-trigger's offsets stay (no graph pass with 24 offsets on 55 weak samples)
    from magfilter.estimators.offsets import first_pass_offsets

    shot, ch, _, _, _ = late_weak
    cfg = load_config(overrides={"seed": {"workers": 1}})
    got, info = first_pass_offsets(shot, ch, cfg)
    assert got.offset_kind == "pretrigger" and "no first pass" in info["auto_offsets"]
    assert np.sqrt(np.mean((got.offset / got.noise) ** 2)) < 0.6    # the true offsets are 0
