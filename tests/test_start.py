"""The batch start's cheap paths: the compiled Levenberg-Marquardt fit and its
fall-back, the line guesses against :func:`seed.line_guess`, the warm solve
that spares the guesses, the cap on records where no window is determined,
and the re-seed's carried-over pointwise fits."""

import warnings

import numpy as np
import pytest
from conftest import small_shot

from magfilter.campaign import PM_P0, PM_X0
from magfilter.config import load_config
from magfilter.estimators import fluxfit, run_method, seed, trajectory
from magfilter.layouts import load_layout
from magfilter.preprocess import analyse_channels
from magfilter.scenario import simulate_process_model


def _near_shot(s: int, noise: float = 0.001, rate: float = 5e4):
    """A process-model shot whose record starts 0.7 m before the array (as
    ``benchmarks/ukf_updates.py``'s near start), its channel analysis and
    the default configuration."""
    coils = load_layout("eight")
    x0 = PM_X0.copy()
    x0[0] = -0.7
    n = int(round(1.3 / x0[3] * rate))
    cfg = load_config()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        shot = simulate_process_model(coils, np.arange(n) / rate, x0, PM_P0, cfg.model.q_accel, cfg.model.q_dipole,
                                      0.0, s)
        sigma = noise * float(np.max(np.ptp(shot.voltage, axis=0)))
        shot.voltage = shot.voltage + sigma * np.random.default_rng(10_000 + s).standard_normal(shot.voltage.shape)
        shot.noise_std = np.full(len(coils), sigma)
        shot.prior = None
        ch = analyse_channels(shot)
    return shot, ch, cfg


@pytest.fixture(scope="module")
def sand():
    shot = small_shot("sand_target", noise=0.001)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ch = analyse_channels(shot)
    return shot, ch, fluxfit.flux_problem(shot, ch)


def _determined(pb, sc):
    return np.flatnonzero(fluxfit.determined_samples(pb, sc)[0])


def test_compiled_lm_fit_equals_scipy_lm(sand):
    """``fluxfit.fit_lm`` (compiled) reaches scipy's LM fit (``fit_one(...,
    lm_only=True)``) from the same grid start: same sum of squares, same
    parameters and covariance; its Jacobian is ``fluxfit.jacobian``'s."""
    shot, ch, pb = sand
    ks = _determined(pb, load_config().seed)
    assert ks.size > 20
    for k in ks[:: max(ks.size // 8, 1)]:
        cols = np.flatnonzero(pb.usable[k])
        g = fluxfit.grid_start(pb, k, cols)
        x, c, f, ok = fluxfit.fit_lm(pb, k, g)
        xs, cs, fs, _ = fluxfit.fit_one(pb, k, g, lm_only=True)
        assert ok
        assert f == pytest.approx(fs, rel=1e-9)
        assert np.allclose(x, xs, rtol=0, atol=1e-6)
        sd = np.sqrt(np.diag(cs))
        assert np.allclose(c / np.outer(sd, sd), cs / np.outer(sd, sd), rtol=0, atol=1e-5)
        # the kernel's Jacobian away from the minimum
        th = g + 0.01
        res, jac = np.empty(cols.size), np.empty((cols.size, 6))
        fluxfit._whitened_fit(th, np.ascontiguousarray(pb.position[cols]), np.ascontiguousarray(pb.axis[cols]),
                              np.ascontiguousarray(pb.flux[k, cols]), np.ascontiguousarray(pb.sigma[k, cols]),
                              pb.pscale, pb.mscale, res, jac)
        ref = fluxfit.jacobian(th, pb, k, cols)
        assert np.max(np.abs(jac - ref)) < 1e-12 * np.max(np.abs(ref))
        assert np.allclose(res, fluxfit.residual(th, pb, k, cols, np.empty(len(shot.coils))), rtol=1e-12, atol=1e-12)


def test_a_failed_lm_fit_falls_back_to_nelder_mead(sand):
    """From a start on a coil (no finite field) the compiled LM gives no fit;
    the line guesses' warm fit then takes Nelder-Mead then LM from the same
    start (``fit_one``), and counts it."""
    shot, ch, pb = sand
    k = int(_determined(pb, load_config().seed)[0])
    x0 = np.r_[pb.position[0] / pb.pscale, 1.0, 0.0, 0.0]
    assert not fluxfit.fit_lm(pb, k, x0)[3]
    lg = seed.LineGuesses()
    x, c, f = lg._fit(pb, k, x0)
    xr, cr, fr, _ = fluxfit.fit_one(pb, k, x0)
    assert lg.lm_failures == 1 and lg.fits == 1
    assert np.isfinite(f) and f == fr and np.array_equal(x, xr) and np.array_equal(c, cr, equal_nan=True)
    # a finite start does not fall back
    lg._fit(pb, k, x)
    assert lg.lm_failures == 1 and lg.fits == 2


def test_line_guesses_equal_line_guess():
    """Where no warm fit loses the track (so ``fit_run`` makes no grid
    restart), the line guesses are :func:`seed.line_guess`'s over ``w`` and
    ``2 w`` samples, from one cold start per window and 3 w fits."""
    shot, ch, cfg = _near_shot(1)
    sc = cfg.seed
    w = int(sc.init_window)
    pb = fluxfit.flux_problem(shot, ch)
    checked = 0
    for end in (80, 120, 160):
        ref = [seed.line_guess(shot, ch, end, win, sc) for win in (w, 2 * w)]
        idx = np.arange(end - 2 * w + 1, end + 1)
        costs = fluxfit.fit_run(idx, pb)[2]
        dof = pb.usable[idx].sum(axis=1) - 6
        if np.any(costs > 25.0 * dof) or any(r is None for r in ref):
            continue
        lg = seed.LineGuesses()
        got = lg(shot, pb, end, w, sc)
        assert len(got) == 2 and lg.fits == 3 * w and lg.grid_starts == 2 and lg.lm_failures == 0
        for a, b in zip(got, ref):
            assert np.allclose(a, b, rtol=1e-6, atol=1e-9), (a - b)
        checked += 1
    assert checked >= 2


def test_a_consistent_warm_solve_spares_the_line_guesses():
    """Once an attempt's solve is consistent, the next attempt starts from its
    trajectory alone when that solve is consistent too: one solve, no
    pointwise fit; the scan's start is the one :func:`trajectory.scan_start` gives."""
    shot, ch, cfg = _near_shot(0)
    w = int(cfg.seed.init_window)
    first = max(int(ch.trigger), 0)
    search = trajectory.BatchStart(cfg)
    spared = 0
    got = None
    for end in range(first + 2 * w - 1, shot.n_samples - 1, int(cfg.seed.start_stride)):
        warm = search.trajectory is not None
        fits, solves = search.guesses.fits, search.solves
        got = search.attempt(shot, ch, end, first)
        if warm and search.trajectory is not None and search.trajectory[2] == end and search.solves == solves + 1:
            assert search.guesses.fits == fits
            spared += 1
        if got is not None:
            break
    assert got is not None and spared >= 1
    ref = trajectory.scan_start(shot, ch, cfg)
    assert ref[0][0] == got[0][0] and np.array_equal(ref[0][1], got[0][1])


def test_the_attempt_cap_spaces_attempts_and_says_so():
    """With no window accepted (a position std threshold no window meets),
    after ``[seed] start_attempts`` failures the gap to the next attempt
    doubles each time; the scan says so, and so does the causal track (the
    Tracker's search, whose start then falls to the batch start accepted up
    to ``[seed] max_position_std`` in the pointwise seed's place: this
    record has no pre-trigger, ``Tracker._passed_batch``)."""
    shot, ch, _ = _near_shot(1)
    cfg = load_config(overrides={"seed": {"start_attempts": 2, "start_position_std": 1e-5}})
    w, stride = int(cfg.seed.init_window), int(cfg.seed.start_stride)
    first = max(int(ch.trigger), 0)
    search = trajectory.BatchStart(cfg)
    made = []
    for end in range(first + 2 * w - 1, shot.n_samples - 1, stride):
        before = search.attempts
        assert search.attempt(shot, ch, end, first) is None
        if search.attempts > before:
            made.append(end)
    gaps = np.diff(made)
    assert len(made) >= 4 and search.skipped > 0
    assert list(gaps[:2]) == [stride, 2 * stride] and np.all(gaps[2:] == 2 * gaps[1:-1])
    assert search.capped_at == made[1]
    note = {}
    assert trajectory.scan_start(shot, ch, cfg, note=note) is None
    assert "start_attempts" in note["auto_start_cap"]
    # the whole-record start falls to the pointwise seed and says both
    info = trajectory.start_state(shot, ch, cfg)[3]
    assert info["init_source"] == "pointwise" and info["auto_start_cap"] == note["auto_start_cap"]
    # without the cap every attempt is made
    free = trajectory.BatchStart(load_config(overrides={"seed": {"start_attempts": 0, "start_position_std": 1e-5}}))
    for end in range(first + 2 * w - 1, shot.n_samples - 1, stride):
        free.attempt(shot, ch, end, first)
    assert free.skipped == 0 and free.capped_at is None and free.attempts > search.attempts
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        tr = run_method(shot, "ukf", cfg)
    assert tr.info["init_source"] == "batch" and "start_attempts" in tr.info["auto_start_cap"]
    assert "< [seed] max_position_std" in tr.info["auto_init"]


def test_the_pointwise_seed_reuses_its_cold_fits():
    """``initial_state(cold=...)``: a second call on the same record with the
    same channel analysis gives the same seed, fitting only the window."""
    shot, ch, cfg = _near_shot(1)
    cold = {}
    with np.errstate(all="ignore"):
        a = seed.initial_state(shot, cfg, ch, cold=cold)
        b = seed.initial_state(shot, cfg, ch, cold=cold)
        c = seed.initial_state(shot, cfg, ch)
    assert len(cold) > 0
    assert a[0] == b[0] == c[0]
    for u, v in ((a, b), (a, c)):
        assert np.array_equal(u[1], v[1]) and np.array_equal(u[2], v[2])
    assert b[3]["init_fits"] == 2 * int(cfg.seed.init_window) < a[3]["init_fits"] == c[3]["init_fits"]


def _scipy_nelder_mead(pb, k, cols, x0):
    """``common.nm_then_lm``'s Nelder-Mead on sample ``k`` (scipy's)."""
    from scipy.optimize import minimize

    buf = np.empty(pb.position.shape[0])
    nm = minimize(lambda th: float(np.sum(fluxfit.residual(th, pb, k, cols, buf) ** 2)), x0, method="Nelder-Mead",
                  options={"initial_simplex": np.vstack([x0, x0 + np.diag(fluxfit.NM_STEP)]), "xatol": 1e-4,
                           "fatol": 1e-4, "maxiter": 1200, "maxfev": 1200})
    return float(nm.fun), nm.x


def test_the_compiled_nelder_mead_is_scipys_to_the_bit(sand):
    """``fluxfit.nelder_mead`` (the compiled copy of scipy's Nelder-Mead that
    ``fit_one`` uses) gives scipy's sum of squares and parameters to the
    bit, from grid starts and from poor starts; where it cannot promise
    that (a start on a coil: costs tie at infinity) it runs scipy's."""
    shot, ch, pb = sand
    ks = _determined(pb, load_config().seed)
    rng = np.random.default_rng(4)
    n = 0
    for k in ks[:: max(ks.size // 10, 1)]:
        cols = np.flatnonzero(pb.usable[k])
        for x0 in (fluxfit.grid_start(pb, k, cols), rng.normal(size=6)):
            got, ref = fluxfit.nelder_mead(pb, k, cols, x0), _scipy_nelder_mead(pb, k, cols, x0)
            assert got[0] == ref[0] and np.array_equal(got[1], ref[1])
            n += 1
    assert n >= 16
    k = int(ks[0])
    cols = np.flatnonzero(pb.usable[k])
    x0 = np.r_[pb.position[cols[0]] / pb.pscale, 1.0, 0.0, 0.0]
    assert not fluxfit.nelder_mead_kernel(np.vstack([x0, x0 + np.diag(fluxfit.NM_STEP)]), 1200, 1e-4, 1e-4,
                                          pb.pscale, pb.mscale, pb.position, pb.axis, pb.flux[k], pb.sigma[k],
                                          cols)[2]
    got, ref = fluxfit.nelder_mead(pb, k, cols, x0), _scipy_nelder_mead(pb, k, cols, x0)
    assert got[0] == ref[0] and np.array_equal(got[1], ref[1])


def test_the_compiled_sum_is_numpys_to_the_bit():
    """``fluxfit._np_sum`` (the Nelder-Mead cost's sum) is ``np.sum`` to the
    bit up to numpy's pairwise block."""
    rng = np.random.default_rng(5)
    for n in range(fluxfit.PAIRWISE_BLOCK + 1):
        a = rng.random(n) * 10.0 ** rng.uniform(-6, 6, n)
        assert fluxfit._np_sum(a, n) == np.sum(a)


def test_the_polarity_checks_compiled_refits_give_scipys_slopes(monkeypatch):
    """The polarity check's leave-one-sensor-out refits (compiled LM) give
    the slopes scipy's LM gives to 1e-3 (scipy's default tolerances, 1e-8,
    stop it a little short of the minimum the compiled fit reaches; the
    slopes are about +-1 against a -0.3 limit), and the same flipped channel."""
    from scipy.optimize import least_squares

    from magfilter import health

    shot = small_shot("sand_target", noise=0.001, seed=3)
    shot.voltage[:, 25] *= -1
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ch = analyse_channels(shot)
    flipped, slope = health.polarity_check(shot, ch)
    monkeypatch.setattr(health, "_left_out_fit", lambda pb, k, keep, x0, buf: least_squares(
        lambda th: fluxfit.residual(th, pb, k, keep, buf), x0, jac=lambda th: fluxfit.jacobian(th, pb, k, keep),
        method="lm").x)
    ref_flipped, ref = health.polarity_check(shot, ch)
    assert np.flatnonzero(flipped).tolist() == np.flatnonzero(ref_flipped).tolist() == [25]
    assert np.array_equal(np.isnan(slope), np.isnan(ref)) and np.sum(np.isfinite(ref)) > 20
    assert np.nanmax(np.abs(slope - ref)) < 1e-3


def test_the_grid_starts_least_squares_is_lapacks(sand):
    """The grid start's per-candidate moment solve (``fluxfit._small_lstsq``,
    Gram-Schmidt) gives ``np.linalg.lstsq``'s moments and sums of squares to
    rounding and the same best candidate; a rank-deficient system gets
    lstsq's minimum-norm solution."""
    shot, ch, pb = sand
    cand = fluxfit.grid_candidates(pb)
    rcond = np.finfo(float).eps * 30
    q, r, qb = np.empty((30, 3)), np.empty((3, 3)), np.empty(3)
    ks = _determined(pb, load_config().seed)
    for k in ks[:: max(ks.size // 6, 1)]:
        cols = np.flatnonzero(pb.usable[k])
        w = 1.0 / pb.sigma[k, cols]
        cost, moment = fluxfit.grid_costs(cand, np.ascontiguousarray(pb.position[cols]),
                                          np.ascontiguousarray(pb.axis[cols]), np.ascontiguousarray(pb.flux[k, cols]), w)
        ref = np.full(cand.shape[0], np.inf)
        for i in range(0, cand.shape[0], 7):
            a = np.stack([coil_flux(cand[i], e, pb.position[cols], pb.axis[cols]) * w for e in np.eye(3)], axis=1)
            m = np.linalg.lstsq(a, pb.flux[k, cols] * w, rcond=None)[0]
            ref[i] = np.sum((a @ m - pb.flux[k, cols] * w) ** 2)
            assert np.allclose(moment[i], m, rtol=1e-9, atol=1e-12 * np.max(np.abs(m)))
            assert cost[i] == pytest.approx(ref[i], rel=1e-9)
        assert np.argmin(cost[::7]) == np.argmin(ref[::7])
    a = np.random.default_rng(6).normal(size=(30, 3))
    a[:, 2] = 2.0 * a[:, 0]
    b = np.random.default_rng(7).normal(size=30)
    q = np.empty((30, 3))
    assert np.allclose(fluxfit._small_lstsq(a, b, rcond, q, r, qb), np.linalg.lstsq(a, b, rcond=rcond)[0],
                       rtol=1e-12, atol=1e-14)


def coil_flux(p: np.ndarray, m: np.ndarray, position: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """Field of the dipole ``m`` at ``p`` along each coil's axis (numpy, from physics)."""
    from magfilter.physics import coil_flux_density

    return coil_flux_density(p[None], m[None], position, axis)[0]


def test_a_passed_peak_without_pretrigger_starts_from_the_batch_solve():
    """On a record without a pre-trigger whose signal passed its first peak
    (the near process-model shot of seed 16: the first coil plane passed,
    the field weak between the planes) before a batch start fell below
    ``[seed] start_position_std``, the Tracker starts from the batch solve
    accepted up to ``max_position_std`` (``Tracker._passed_batch``), not
    from the pointwise fallback, whose constant of integration is not
    known there: before, the filter started at sample 40 from a pointwise
    seed 74 mm off along x, its first estimate's position NEES far above
    chi-square's 0.999 quantile."""
    from scipy.stats import chi2

    shot, _, _ = _near_shot(16)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        tr = run_method(shot, "ukf", {"seed": {"workers": 1}})
    k0 = int(np.flatnonzero(tr.valid)[0])
    assert tr.info["init_source"] == "batch"
    assert "< [seed] max_position_std" in tr.info["auto_init"]
    e = tr.state[k0, :3] - shot.truth[k0, :3]
    assert float(e @ np.linalg.solve(tr.covariance[k0, :3, :3], e)) < chi2.ppf(0.999, 3)
    assert np.linalg.norm(e) < 0.01


def test_the_causal_start_fits_the_offsets_from_the_records_first_sample_only_where_asked():
    """``[seed] start_offsets = "record"``: on a late 1 % record whose quiet pre-trigger holds the
    projectile's far field (process model seed 4, 0.7 m start: the bound_many draw the causal ukf lost),
    the Tracker's attempt at sample 142 with those offsets exact is not consistent; asked, the attempt
    is solved again over the window from the record's first sample with the offsets unknowns, and
    accepted with its position inside its 99 % ellipsoid; not asked, or on a re-seed's search
    (``from_record`` False), it is refused as before.  (One attempt of each and the causal run: ~5 s CPU,
    the solves over 143 samples with 12 offsets.)"""
    from magfilter.data import Shot

    full, _, _ = _near_shot(4, 0.01)
    end = 142
    shot = Shot(full.time[:end + 2], full.voltage[:end + 2], full.coils, noise_std=full.noise_std, source="p")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ch = analyse_channels(shot)
    assert trajectory.quiet_offsets(ch)
    cfg = load_config()
    asked = load_config(overrides={"seed": {"start_offsets": "record"}})
    assert trajectory.BatchStart(cfg, offsets=True, from_record=True).attempt(shot, ch, end) is None
    assert trajectory.BatchStart(asked, offsets=True).attempt(shot, ch, end) is None
    got = trajectory.BatchStart(asked, offsets=True, from_record=True).attempt(shot, ch, end)
    assert got is not None
    (k0, x0, p0), info = got
    assert k0 == end + 1 and info["init_window_first"] == 0 and "start_offsets = record" in info["auto_init"]
    assert info["init_position_std_m"] < asked.seed.start_position_std and np.any(info["init_offsets_V"] != 0)
    e = x0[:3] - full.truth[k0, :3]
    assert e @ np.linalg.solve(p0[:3, :3], e) < 11.34
    # the causal filter over the record starts there, on the pre-trigger's offsets plus the fit's estimates
    # (not corrected for a far field first: the fit's unknowns are about the pre-trigger's mean itself)
    from magfilter.estimators import ukf

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        run, tr = ukf.causal_run(full, asked)
        whole = analyse_channels(full)
    assert tr.init[0] == k0 and tr._ch.offset_kind == "batch start"
    np.testing.assert_allclose(tr._ch.offset, whole.offset + tr.start_info["init_offsets_V"], rtol=0, atol=1e-15)
