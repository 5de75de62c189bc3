"""The check of the batch start's offsets against the record after it
(:func:`magfilter.estimators.offset_states.start_offsets_checked`): a start whose offsets are several
of their std off fails it, and the filter from the widened prior covers the
truth where the narrow one did not; a start whose offsets are drawn from
their own prior passes, and its prior is kept."""

from __future__ import annotations

import numpy as np
from conftest import LATE_K0, LATE_SIG, late_figures, late_start

from magfilter.estimators import kalman, offset_states, ukf

K0, SIG = LATE_K0, LATE_SIG      # where the causal batch start starts on this record; the start's offsets' std


def _check(shot, fch, init, info, y0, pa0):
    cfg = ukf.as_config({})
    o = kalman.filter_options(cfg)
    return offset_states.start_offsets_checked(shot, fch, K0, init, y0, pa0, info, float(cfg.model.q_accel),
                                             float(cfg.model.q_dipole), float(o["model_error"]), float(o["gate"]),
                                             int(o["iterations"]))


def _figures(shot, fch, init, y0, pa):
    """Position RMSE (m) and 95 % coverage, over the samples inside the array (from the start on), of the
    filter with the offsets as states from ``(y0, pa)``."""
    cfg = ukf.as_config({})
    o = kalman.filter_options(cfg)
    zm = ukf.Observations(shot.coils, fch).whiten(shot.voltage)
    run, _ = offset_states.offsets_filter(shot, float(cfg.model.q_accel), float(cfg.model.q_dipole), init, fch, zm, y0, pa,
                                          float(o["model_error"]), float(o["gate"]), int(o["iterations"]))
    return late_figures(shot, run.x, run.p, K0)


def test_a_start_several_std_off_fails_and_the_widened_prior_covers(late_shot):
    shot, ch = late_shot
    c = len(shot.coils)
    signs = np.where(np.random.default_rng(3).random(c) < 0.5, -1.0, 1.0)
    fch, init, info, y0, pa0 = late_start(shot, ch, 5.0 * SIG * signs)      # 5 std off on every coil
    pa, figures, said = _check(shot, fch, init, info, y0, pa0)
    assert said.startswith("failed") and figures["start_offsets_check_p"] < 1e-3
    assert figures["start_offsets_widened"] > 2.0 and figures["start_offsets_check_p_after"] > 1e-3
    rmse0, cov0 = _figures(shot, fch, init, y0, pa0)
    rmse1, cov1 = _figures(shot, fch, init, y0, pa)
    # (0.84 mm at 0.40 from the narrow prior, 0.58 mm at 0.90 from the widened one)
    assert cov0 < 0.6 and cov1 >= 0.85 and rmse1 < 0.8 * rmse0, (rmse0, cov0, rmse1, cov1)


def test_a_start_drawn_from_its_prior_passes(late_shot):
    shot, ch = late_shot
    c = len(shot.coils)
    fch, init, info, y0, pa0 = late_start(shot, ch, SIG * np.random.default_rng(4).normal(size=c))
    pa, figures, said = _check(shot, fch, init, info, y0, pa0)
    assert said.startswith("passed") and figures["start_offsets_widened"] == 1.0
    assert figures["start_offsets_check_p"] > 1e-3 and pa is pa0
