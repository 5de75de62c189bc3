"""Strict TOML reading shared by layouts, scenarios and estimator configs:
unknown keys, wrong types, non-finite numbers and values outside their
allowed range are refused in one line naming the file and the key.

The estimator configuration is typed: one frozen dataclass per TOML table
(:class:`ModelConfig`, :class:`SeedConfig`, :class:`UkfConfig`,
:class:`GraphConfig`, :class:`HealthConfig`), gathered in :class:`Config`
and built by :func:`load_config`; every field carries its default, unit and
meaning.  The estimators read their sections (``cfg.ukf.gate``); nothing
outside this module looks the configuration up by string."""

from __future__ import annotations

import dataclasses
import importlib.resources
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .data import MagfilterError


def builtin_dir() -> Path:
    """The built-in scenarios and layouts: the package data ``magfilter.builtin``.

    In a checkout this is the repository's ``scenarios/`` folder (mapped onto
    the package by ``pyproject.toml``); in a wheel it is installed inside the
    package.
    """
    return Path(str(importlib.resources.files("magfilter.builtin")))


def read_toml(path: str | Path) -> dict:
    """Parse a TOML file; any failure is a :class:`MagfilterError`."""
    import stat

    p = Path(path)
    try:
        if p.exists() and not stat.S_ISREG(p.stat().st_mode) and not p.is_dir():
            raise MagfilterError(str(p), "", "is not a regular file (a FIFO or device); give the file itself")
        with open(p, "rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        raise MagfilterError(str(p), "", "no such file") from None
    except tomllib.TOMLDecodeError as e:
        raise MagfilterError(str(p), "", f"not valid TOML ({str(e).splitlines()[0] if str(e) else e})") from None
    except UnicodeDecodeError as e:
        raise MagfilterError(str(p), "", f"is not UTF-8 text (undecodable byte at offset {e.start}); "
                                         "TOML files are UTF-8") from None
    except IsADirectoryError:
        raise MagfilterError(str(p), "", "is a folder, expected a TOML file") from None
    except OSError as e:
        raise MagfilterError(str(p), "", f"cannot be read ({e.strerror})") from None


def check_keys(table: dict, allowed: dict[str, type | tuple], source: str, where: str,
               required: tuple[str, ...] = ()) -> None:
    """Refuse unknown keys, missing required keys and values of the wrong type.

    Parameters
    ----------
    table : dict
        The parsed TOML table.
    allowed : dict key -> type or tuple of types
        ``float`` accepts ints too.
    source, where : str
        File name and table path, for the error message.
    """
    if not isinstance(table, dict):
        raise MagfilterError(source, where, "must be a table")
    for key in table:
        if key not in allowed:
            raise MagfilterError(source, f"{where}.{key}" if where else key,
                                 f"unknown key (allowed: {', '.join(sorted(allowed))})")
    for key in required:
        if key not in table:
            raise MagfilterError(source, f"{where}.{key}" if where else key, "is required")
    for key, val in table.items():
        types = allowed[key] if isinstance(allowed[key], tuple) else (allowed[key],)
        name = f"{where}.{key}" if where else key
        if isinstance(val, float) and not math.isfinite(val):
            raise MagfilterError(source, name, f"is {val}, must be a finite number")
        if float in types and isinstance(val, int) and not isinstance(val, bool):
            continue
        if not isinstance(val, types) or (isinstance(val, bool) and bool not in types):
            names = "/".join(t.__name__ for t in types)
            raise MagfilterError(source, name, f"must be {names}, got {type(val).__name__}")


def vector(val: Any, source: str, where: str, n: int = 3) -> list[float]:
    """A list of ``n`` finite numbers from TOML."""
    if not isinstance(val, list) or len(val) != n or not all(
            isinstance(x, (int, float)) and not isinstance(x, bool) for x in val):
        raise MagfilterError(source, where, f"must be a list of {n} numbers")
    if not all(math.isfinite(x) for x in val):
        raise MagfilterError(source, where, f"is {val}, must be finite numbers")
    return [float(x) for x in val]


INF = math.inf

RANGES: dict[str, tuple] = {
    # key: (low, high, low_open, high_open) for numbers, or a tuple of allowed strings
    "model.q_accel": (0.0, INF, False, True),
    "model.q_dipole": (0.0, INF, False, True),
    "model.model_error": (0.0, 1.0, False, False),
    "model.source": ("auto", "dipole", "multipole", "cylinder"),
    "seed.min_channels": (6, INF, False, True),
    "seed.max_position_std": (0.0, INF, True, True),
    "seed.init_position_std": (0.0, INF, True, True),
    "seed.snr": (0.0, INF, False, True),
    "seed.min_relative_signal": (0.0, 1.0, False, True),
    "seed.workers": (1, 256, False, False),
    "seed.chunk": (1, INF, False, True),
    "seed.derivative_half_width": (1, INF, False, True),
    "seed.init_window": (3, INF, False, True),
    "seed.start": ("batch", "pointwise"),
    "seed.start_position_std": (0.0, INF, True, True),
    "seed.start_window": (16, INF, False, True),
    "seed.start_passes": (1, 20, False, False),
    "seed.start_stride": (1, INF, False, True),
    "seed.start_attempts": (0, INF, False, True),
    "seed.far_refit": ("sample", "mean"),
    "seed.start_offsets": ("pretrigger", "record"),
    "ukf.alpha": (0.0, 1.0, True, False),
    "ukf.beta": (0.0, INF, False, True),
    "ukf.kappa": (-12.0, INF, True, True),
    "ukf.gate": (0.0, INF, True, True),
    "ukf.divergence_window": (1, INF, False, True),
    "ukf.backend": ("fast", "filterpy"),
    "ukf.update": ("iekf", "ukf"),
    "ukf.iterations": (1, 50, False, False),
    "ukf.smoother_passes": (1, 10, False, False),
    "ukf.recoveries": (0, 1000, False, False),
    "ukf.smoother_offsets": ("variables", "fixed"),
    "ukf.consider_offsets": ("auto", "all", "start"),
    "ukf.consider_start": ("window", "zero"),
    "ukf.offset_states": ("auto", "on", "off"),
    "ukf.start_offsets_check": ("auto", "causal", "off"),
    "ukf.smoother_rest": ("cut", "hold", "keep"),
    "ukf.signal_cut": ("strong", "left"),
    "ukf.smoother_from": ("trigger", "pretrigger"),
    "ukf.stop_walk": ("rise", "plateau"),
    "ukf.offset_prior": (0.0, INF, True, True),
    "graph.robust": ("huber", "cauchy", "none"),
    "graph.robust_k": (0.0, INF, True, True),
    "graph.max_iterations": (1, INF, False, True),
    "graph.offset_prior": (0.0, INF, True, True),
    "graph.gain_prior": (0.0, INF, True, True),
    "graph.lag": (0.0, INF, False, True),
    "health.offsets": ("auto", "pretrigger"),
    "graph.fixedlag_solver": ("filter", "gtsam"),
    "graph.max_position_std": (0.0, INF, True, True),
    "graph.signal_cut": ("left", "strong"),
    "graph.drag_model": ("auto", "none", "poncelet"),
    "graph.drag_c0_bound": ("none", "hinge"),
    "graph.pretrigger_offsets": ("variables", "fixed"),
    "graph.drag_q_accel": (0.0, INF, False, True),
    "graph.motion": ("white_accel", "white_jerk"),
    "graph.q_jerk": (0.0, INF, True, True),
    "graph.drag_q_select": ("likelihood", "fixed"),
    "graph.q_dipole_select": ("auto", "likelihood", "fixed"),
    "graph.q_accel_select": ("fixed", "likelihood", "axis"),
    "graph.lever": ("estimated", "test", "shape"),
    "ukf.q_dipole_select": ("auto", "fixed", "slowing"),
}
"""Allowed values of the estimator configuration, checked at load time."""


def _interval(lo, hi, lo_open: bool, hi_open: bool) -> str:
    fmt = lambda x: "inf" if x == INF else f"{x:g}"  # noqa: E731
    return f"{'(' if lo_open else '['}{fmt(lo)}, {fmt(hi)}{')' if hi_open else ']'}"


def check_ranges(cfg: dict, source: str, ranges: dict[str, tuple] | None = None) -> None:
    """Refuse any configured value outside its allowed range or set.

    Parameters
    ----------
    cfg : dict table -> dict key -> value
        The merged configuration.
    source : str
        The config file (for the message).
    ranges : dict, optional
        ``"table.key"`` -> ``(low, high, low_open, high_open)`` or a tuple of
        allowed strings; default :data:`RANGES`.  Keys absent from ``cfg``
        are skipped.

    Raises
    ------
    MagfilterError
        Naming the key, its value and the allowed range.
    """
    for dotted, rule in (RANGES if ranges is None else ranges).items():
        table, key = dotted.split(".", 1)
        if key not in cfg.get(table, {}):
            continue
        val = cfg[table][key]
        if all(isinstance(r, str) for r in rule):
            if val not in rule:
                raise MagfilterError(source, dotted, f"is {val!r}, allowed: {', '.join(map(repr, rule))}")
            continue
        lo, hi, lo_open, hi_open = rule
        bad = (isinstance(val, bool) or not isinstance(val, (int, float)) or not math.isfinite(val)
               or val < lo or val > hi or (lo_open and val == lo) or (hi_open and val == hi))
        if bad:
            raise MagfilterError(source, dotted, f"is {val!r}, allowed range {_interval(lo, hi, lo_open, hi_open)}")


def resolve(name_or_path: str | Path, kind: str) -> Path:
    """A built-in name (``eight``, ``sand_target``) or a file path.

    Parameters
    ----------
    kind : {'layouts', 'scenarios'}
    """
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists():
        return p
    root = builtin_dir()
    base = root / "layouts" if kind == "layouts" else root
    cand = base / f"{name_or_path}.toml"
    if cand.exists():
        return cand
    known = sorted(q.stem for q in base.glob("*.toml")) if base.exists() else []
    raise MagfilterError(str(name_or_path), "", f"no such {kind[:-1]} file or built-in name "
                                                f"(built-in: {', '.join(known) or 'none'})")


# --- the estimator configuration: one frozen dataclass per TOML table ------------------------------------

def _opt(default: Any, unit: str, doc: str) -> Any:
    """A configuration field: its default, unit and meaning, kept with it
    (``dataclasses.fields(ModelConfig)[i].metadata``)."""
    return field(default=default, metadata={"unit": unit, "doc": doc})


@dataclass(frozen=True)
class ModelConfig:
    """``[model]``: the motion and source model (each field's ``metadata``
    holds its ``unit`` and ``doc``; the default is the field's)."""

    q_accel: float = _opt(1e6, "m^2/s^3", "process-noise spectral density of the acceleration (white-noise "
                                          "acceleration per axis)")
    q_dipole: float = _opt(1e10, "A^2 m^4/s^3", "process-noise spectral density of the dipole moment's "
                                                "second derivative, per axis")
    estimate_noise: bool = _opt(False, "", "estimate (q_accel, q_dipole) by maximum innovation likelihood "
                                           "(whole-record filters)")
    model_error: float = _opt(0.0, "1 (relative)", "relative model error: each channel's variance is "
                                                   "sigma^2 + (model_error V)^2; in [0, 1]")
    source: str = _opt("auto", "", "source model: auto, dipole, multipole or cylinder")
    shape: tuple[float, ...] = _opt((), "m^n per order", "fixed axial multipole coefficients c_2 .. c_5 "
                                                         "(at most 4) for the filters; empty: none")


@dataclass(frozen=True)
class SeedConfig:
    """``[seed]``: the pointwise fits (the AFRL baselines and the filters'
    seed)."""

    min_channels: int = _opt(6, "channels", "usable channels a sample needs to be fitted (at least 6)")
    max_position_std: float = _opt(0.02, "m", "largest position std of a valid pointwise fit (and of the "
                                              "seed's fallback fit)")
    init_position_std: float = _opt(0.003, "m", "position std of a fit good enough to seed the filters from")
    snr: float = _opt(20.0, "1", "some channel's integrated field must exceed this many integrated-noise "
                                 "deviations")
    min_relative_signal: float = _opt(0.02, "1 (of the shot's peak)", "the strongest channel's field must "
                                                                       "exceed this fraction of the shot's "
                                                                       "strongest")
    far_field_correction: bool = _opt(True, "", "fit the per-coil integration constants (field at the "
                                                "record's start, offset ramp)")
    workers: int = _opt(2, "processes", "worker processes of the per-sample fits")
    chunk: int = _opt(64, "samples", "consecutive samples per worker task")
    derivative_half_width: int = _opt(3, "samples", "half width of the local quadratic derivative "
                                                    "(velocity, dipole rate)")
    init_window: int = _opt(8, "samples", "consecutive fits the seed's straight line is drawn through")
    start: str = _opt("batch", "", "how the filters start: batch (a short Gauss-Newton trajectory solve over the "
                                   "samples so far, as soon as its covariance says the state is determined) or "
                                   "pointwise (the line through pointwise fits only)")
    start_position_std: float = _opt(0.003, "m", "position std (chi-square scaled) below which the batch start "
                                                 "is accepted (1 cm starts earlier but covers less: "
                                                 "ukf_updates.md)")
    start_window: int = _opt(256, "samples", "longest window of the batch start (a sliding window after that)")
    start_passes: int = _opt(4, "passes", "Gauss-Newton passes of the batch start")
    start_stride: int = _opt(16, "samples", "samples between the whole-record scan's batch-start attempts")
    start_attempts: int = _opt(32, "attempts", "failed batch-start attempts of one search after which the gap to "
                               "the next doubles with each failure (from 2 start_stride on; 0: never)")
    start_offsets: str = _opt("pretrigger", "", "the causal (ukf, stream) batch start on a quiet pre-trigger's "
                              "offsets: pretrigger (taken as exact) or record (opt-in: where no fit about them "
                              "is consistent, the window from the record's first sample with each coil's offset "
                              "an unknown, while the record is at most start_window samples; late 1 % records: "
                              "bound_gap.md session 19)")
    far_refit: str = _opt("sample", "", "when the batch start on a quiet pre-trigger's offsets is fitted again "
                          "about them less the far field its window held: sample (the causal start only, that "
                          "far field above one sample's noise) or mean (opt-in: also the whole-record start, "
                          "and above the window mean's own error noise/sqrt(n), the refit taken where it moves "
                          "the start by more than its std; tumbling late 1 %: ukf better on all 6 seeds, "
                          "fixedlag seeds 1-3 coverage 0.77/0.85/0.77 -> 1.00, but fixedlag seed 5 +15 % RMSE "
                          "and coverage 0.96 -> 0.76, fixedlag valid 0.99 -> 0.80 / 0.98 -> 0.88 on seeds 1-2, "
                          "rts seed 2 +2.4 %: hard_records_notes.md session 18)")


@dataclass(frozen=True)
class UkfConfig:
    """``[ukf]``: the filters (ukf, rts, fixedlag)."""

    alpha: float = _opt(1.0, "1", "sigma-point spread (update = ukf); in (0, 1]")
    beta: float = _opt(2.0, "1", "sigma-point prior-knowledge weight (2: Gaussian)")
    kappa: float = _opt(0.0, "1", "sigma-point secondary scaling")
    gate: float = _opt(6.0, "standard deviations", "per-channel innovation gate")
    divergence_window: int = _opt(50, "samples", "window of the NIS divergence test")
    backend: str = _opt("fast", "", "fast (compiled) or filterpy (the reference UKF)")
    update: str = _opt("iekf", "", "measurement update: iekf (Gauss-Newton iterated EKF) or ukf")
    iterations: int = _opt(1, "steps", "Gauss-Newton steps of the iterated update (at most)")
    smoother_passes: int = _opt(3, "passes", "smoother passes: 1 is RTS; each further one a Gauss-Newton "
                                "step over the whole trajectory, re-linearised about the smoothed track")
    recoveries: int = _opt(3, "re-seeds", "re-seeds allowed after a divergence")
    smoother_offsets: str = _opt("variables", "", "rts's Gauss-Newton passes: each coil's offset a shot-level "
                                 "unknown (variables: 1/sqrt(n) prior from a pre-trigger) or exact (fixed)")
    smoother_rest: str = _opt("hold", "", "rts's passes and the graph on a track that comes to rest inside the "
                              "target, from 1 ms after it comes to rest: hold the state at rest (hold: velocity "
                              "and moment rate 0, those samples' voltages measure the offsets; mechanics.md "
                              "session 13), leave the samples out (cut, session 12) or keep them (keep: noise "
                              "only, whose fit moved the position, moment and offsets)")
    signal_cut: str = _opt("strong", "", "rts's passes, where the offsets are the data's (or the noise at its "
                           "floor): leave out the samples after the last one over 20 deviations (strong), or "
                           "no earlier than where the first RTS pass's track has left the coils' box by 2 std, "
                           "no later than the last sample over 5 deviations (left; on sand_target late 1 % "
                           "seed 1 rts +16-20 %: hard_records_notes.md session 15); the track's "
                           "auto_smoother_after_signal says which and where")
    smoother_from: str = _opt("trigger", "", "rts's backward extension and Gauss-Newton passes begin at the "
                              "trigger, or at the end of the quiet pre-trigger window (pretrigger: the samples "
                              "below the trigger's threshold enter the passes, the track is published from the "
                              "trigger on; late 1 % process-model seed 9 rts 2.01x -> 0.74x the smoothing bound but "
                              "coverage 0.95 -> 0.83; the built-in far 0.1 % rows lose 1-25 % RMSE and up to "
                              "0.14 coverage: bound_gap.md session 18)")
    offset_prior: float = _opt(10.0, "noise deviations", "prior std of the rts offset unknowns where the "
                                                         "first pass gave no std")
    consider_offsets: str = _opt("auto", "", "the causal filter's published covariances carry the error of "
                                 "every offsets' estimate with a std, the pre-trigger's mean too (all), or only the "
                                 "batch start's and the far-field-corrected ones (start: the running step 3-4 us a "
                                 "sample cheaper at 30 coils); auto: all for ukf's whole-record run (track), start "
                                 "for the running Tracker (stream: its 50 kHz loop is not shown to keep up with "
                                 "all; stream.md sessions 12-13); fixedlag (filter solver; any source model) carries "
                                 "it always")
    consider_start: str = _opt("window", "", "where the published covariances carry the offsets' error (the "
                               "consider term), its sensitivity at a batch start fitted about offsets taken as exact: "
                               "window (the fit's own, its window's last pass's Schmidt recursion: the start's error "
                               "through the same offsets; only covariances change: tumbling late 1 % seeds 0-6 ukf coverage up on all 7, "
                               "fixedlag on 3, the 0.1 % grid's 48 rows' states identical: hard_records_notes.md "
                               "session 19) or zero (as before session 19: the term starts from none)")
    offset_states: str = _opt("auto", "", "the causal filter (ukf, Tracker) carries each coil's DC offset as a "
                              "state it updates (on: except from a start whose covariance takes offsets with a "
                              "non-negligible error as exact, or with none in force, which then runs as off and "
                              "says so), or takes the offsets as exact (off: their error only in the noise and the "
                              "consider term); auto: on in ukf's whole-record run where the offsets "
                              "are the batch start's estimates (no pre-trigger measured them), off in the running "
                              "Tracker (stream: the augmented update is not real time at 30 coils); with the offsets as "
                              "states the update is always the iterated EKF's (update = ukf not used there); the "
                              "track's auto_offset_states says which and why")
    start_offsets_check: str = _opt("auto", "", "with the offsets as states from a batch start's estimates, the "
                                    "start's offsets checked against the data after it (where they fail, their "
                                    "prior widened): auto: against the record after the start in ukf's whole-record "
                                    "run (track, the filter then run again from the widened prior), causally in the "
                                    "running Tracker (stream: at looks 64 x 2^j samples after the start, the "
                                    "running posterior widened from there on); causal: causally in both; off: "
                                    "none; the track's auto_start_offsets_check says which and what it found")
    q_dipole_select: str = _opt("auto", "", "rts's q_dipole: where the first RTS pass stops inside the target, "
                                "the filter's innovation likelihood, decades down from [model] q_dipole to 1e8 "
                                "(auto), also where it slows inside the target by more than 10 % (slowing), or as "
                                "configured (fixed); auto is the default since the drag-law covariance of rts's "
                                "chain is a covariance (mechanics.md session 10)")
    stop_walk: str = _opt("rise", "", "rts's q_dipole walk where the track stops inside the target: down "
                          "while the likelihood rises, to 1e8 (rise), or while it is within 2 of its best, to "
                          "1e2, the smallest such value taken (plateau: on sand_stop 1 %, seeds 10-29, the law's "
                          "depth z RMS 0.76 -> 1.05 and c2's error 3.3 -> 2.4 % with eight sensors, but c0 / c2 / "
                          "entry coverage 95 / 90 / 85 -> 85 / 85 / 75 %, and the held track's depth 2.6 -> 6.0 "
                          "mm with ten; mechanics.md session 19)")


@dataclass(frozen=True)
class GraphConfig:
    """``[graph]``: the factor graph (graph, fixedlag)."""

    robust: str = _opt("huber", "", "robust loss of the voltage factors: huber, cauchy or none")
    robust_k: float = _opt(3.0, "noise deviations", "robust loss threshold")
    max_iterations: int = _opt(30, "iterations", "Levenberg-Marquardt iterations at most")
    calibrate: bool | str = _opt("auto", "", "calibration variables: true (offsets and gains), false, "
                                             "\"offsets\", \"auto\" (offsets where no pre-trigger measured "
                                             "them) or \"test\" (auto plus a gains test)")
    offset_prior: float = _opt(10.0, "noise deviations", "prior std of each coil's DC offset variable")
    gain_prior: float = _opt(0.1, "1 (relative)", "prior std of each coil's gain variable (about 1)")
    lag: float = _opt(0.0005, "s", "fixed-lag smoother's lag")
    fixedlag_solver: str = _opt("filter", "", "fixedlag by the filter's RTS recursion (filter) or gtsam's "
                                              "incremental smoother (gtsam)")
    max_position_std: float = _opt(0.01, "m", "the graph ends where the smoothed position std exceeds this")
    signal_cut: str = _opt("left", "", "where the offsets are the data's (or the noise at its floor) the "
                           "graph ends after the last sample over 20 deviations (strong), or no earlier than "
                           "where the RTS track has left the coils' box by 2 std, no later than the last "
                           "sample over 5 deviations (left: sand_target late 1 % RMSE -29..-64 %, "
                           "hard_records_notes.md session 15); the track's auto_graph_after_signal says "
                           "which and where")
    drag_model: str = _opt("auto", "", "\"poncelet\": Poncelet's drag law as the motion model inside the "
                                       "target, (c0, c2) a shot-wide variable; \"none\": constant velocity; "
                                       "\"auto\": poncelet where the track passes through the shot's "
                                       "target planes, none where it stops inside")
    drag_c0_bound: str = _opt("none", "", "the drag variable's c0 >= 0 in the graph's solve: \"hinge\": a "
                                          "one-sided factor (0 for c0 >= 0) and the solution put on the bound "
                                          "where it rests below it, c0's std the data's curvature there "
                                          "(finite_magnet.md, session 18); \"none\": c0 free")
    pretrigger_offsets: str = _opt("variables", "", "offsets a quiet pre-trigger measured: variables with a "
                                                    "1/sqrt(n) prior (variables) or taken as exact (fixed)")
    drag_q_accel: float = _opt(1e2, "m^2/s^3", "white acceleration left with the drag law (0: [model] q_accel; "
                                               "where the walk starts when drag_q_select = likelihood)")
    drag_q_select: str = _opt("likelihood", "", "drag_q_accel by maximum marginal likelihood (likelihood) or as set (fixed)")
    q_dipole_select: str = _opt("auto", "", "the graph's q_dipole by maximum marginal likelihood from [model] q_dipole "
                                           "(likelihood), as set (fixed), or auto: likelihood where the source "
                                           "is a finite body (multipole, cylinder), the drag law is the "
                                           "motion model or the track stops inside the target, else as set "
                                           "(not applied with motion = white_jerk)")
    q_accel_select: str = _opt("fixed", "", "the graph's white acceleration ([model] q_accel, or drag_q_accel "
                                           "with the drag law) as set (fixed), by maximum marginal likelihood "
                                           "(likelihood: one value for the three axes) or per axis (axis: "
                                           "one value for each of x, y, z); not applied with motion = "
                                           "white_jerk")
    lever: str = _opt("shape", "", "a multipole of unknown shape under the drag law: its lever (the "
                                   "magnetic centre ahead of the drag law's point) under a prior from the "
                                   "body's fore-aft asymmetry, 0 +- (|c4| + 2 std c4) / c3 at most the "
                                   "half-length (shape: graph.lever_shape_prior; afrl 25-100 kHz rows "
                                   "-4.8..+0.6 %, finite_magnet.md session 17), under 0 +- 0.1 m "
                                   "(estimated), or tested against 0 by its Bayes factor and held at 0 where "
                                   "that is below 1 (test: afrl_projectile 35 kHz 0.1 % 1.44x -> 1.09x the "
                                   "point dipole, afrl_nosed 25 kHz 1 % +6-8 % on two of three seeds, "
                                   "session 16); the track's auto_lever says which")
    motion: str = _opt("white_accel", "", "motion model: white acceleration, or white jerk (acceleration variables)")
    q_jerk: float = _opt(1e12, "m^2/s^5", "white jerk spectral density (graph.motion = \"white_jerk\")")


@dataclass(frozen=True)
class HealthConfig:
    """``[health]``: the channel checks before the estimators."""

    polarity_check: bool = _opt(True, "", "leave out channels whose sign disagrees with the array-wide fit "
                                          "(a whole-record check)")
    gain_check: bool = _opt(True, "", "leave out channels with a gain or range slip")
    offsets: str = _opt("auto", "", "auto (a first pass estimates offsets no pre-trigger measured) or "
                                    "pretrigger (the pre-trigger's only)")


@dataclass(frozen=True)
class Config:
    """The estimator configuration, one typed section per TOML table
    (:func:`load_config` builds it; :meth:`replace` derives one)."""

    model: ModelConfig = field(default_factory=ModelConfig)
    seed: SeedConfig = field(default_factory=SeedConfig)
    ukf: UkfConfig = field(default_factory=UkfConfig)
    graph: GraphConfig = field(default_factory=GraphConfig)
    health: HealthConfig = field(default_factory=HealthConfig)

    def replace(self, **tables: dict[str, Any]) -> Config:
        """A copy with some fields changed: ``cfg.replace(graph={"calibrate": "offsets"})``
        (:func:`dataclasses.replace` per table; the values are not checked)."""
        return dataclasses.replace(self, **{t: dataclasses.replace(getattr(self, t), **v) for t, v in tables.items()})

    def to_dict(self) -> dict[str, dict[str, Any]]:
        """The configuration as TOML-like nested dicts (the multipole shape as a list)."""
        out = dataclasses.asdict(self)
        out["model"]["shape"] = list(out["model"]["shape"])
        return out


TABLES: dict[str, type] = {f.name: f.default_factory for f in dataclasses.fields(Config)}
"""TOML table name -> its dataclass."""

_TYPES = {"float": float, "int": float, "bool": bool, "str": str, "tuple[float, ...]": list, "bool | str": (bool, str)}
"""A field's annotation -> the TOML types it accepts (an int field accepts integral floats, as before)."""


def _table_types(cls: type) -> dict[str, type | tuple]:
    return {f.name: _TYPES[f.type] for f in dataclasses.fields(cls)}


def _section(cls: type, values: dict[str, Any], source: str, table: str) -> Any:
    """One table's dataclass from its merged, checked values."""
    out = {}
    for f in dataclasses.fields(cls):
        if f.name not in values:
            continue
        v = values[f.name]
        if f.type == "int" and not isinstance(v, bool):
            if v != int(v):
                raise MagfilterError(source, f"{table}.{f.name}", f"must be an integer, got {v!r}")
            v = int(v)
        elif f.type == "float":
            v = float(v)
        elif f.type.startswith("tuple"):
            v = tuple(v)
        out[f.name] = v
    return cls(**out)


def load_config(path: str | Path | None = None, overrides: dict | None = None) -> Config:
    """Defaults, updated from a TOML config file and then from ``overrides``
    (a dict of tables, ``{"model": {"q_accel": 1e5}}``).

    The file's tables are those of :class:`Config` (``[model]``, ``[seed]``,
    ``[ukf]``, ``[graph]``, ``[health]``); keys it omits keep the defaults.
    Unknown tables and keys, values of the wrong type and values outside
    :data:`RANGES` are refused in one line naming the file and the key.
    """
    doc = read_toml(path) if path else {}
    src = str(path)
    check_keys(doc, dict.fromkeys(TABLES, dict), src, "")
    check_keys(overrides or {}, dict.fromkeys(TABLES, dict), src if path else "config", "")
    merged: dict[str, dict[str, Any]] = {t: {} for t in TABLES}
    for layer in (doc, overrides or {}):
        for table, vals in layer.items():
            check_keys(vals, _table_types(TABLES[table]), src, table)
            merged[table].update(vals)
    full = {t: {**dataclasses.asdict(cls()), **merged[t]} for t, cls in TABLES.items()}
    check_ranges(full, src if path else "config")
    if full["graph"]["calibrate"] not in (True, False, "auto", "offsets", "test"):
        raise MagfilterError(src, "graph.calibrate", "must be true, false, \"auto\", \"offsets\" or \"test\", "
                                                     f"got {full['graph']['calibrate']!r}")
    if full["seed"]["start_window"] < 2 * full["seed"]["init_window"]:
        # the batch start's window holds its two straight-line guesses of init_window fits each
        raise MagfilterError(src, "seed.start_window", f"is {full['seed']['start_window']}, must be at least twice "
                                                       f"seed.init_window ({full['seed']['init_window']})")
    return Config(**{t: _section(cls, merged[t], src, t) for t, cls in TABLES.items()})


def as_config(config: str | Path | dict | Config | None) -> Config:
    """A :class:`Config` from what callers pass: a Config (as it is), a
    dict of overrides, a TOML file's path, or None (the defaults)."""
    if isinstance(config, Config):
        return config
    if isinstance(config, dict):
        return load_config(overrides=config)
    return load_config(config)
