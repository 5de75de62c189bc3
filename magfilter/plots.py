"""Matplotlib figures of shots and tracks (PNG), readable without a legend hunt:
labelled axes with units, lines labelled where they end, time limits set to
where the projectile is near the array."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from .data import Shot, Track
from .preprocess import analyse_channels

COLOURS = {"pointwise": "tab:orange", "twosample": "tab:brown", "polynomial": "tab:purple",
           "ukf": "tab:blue", "rts": "tab:green", "graph": "tab:red", "fixedlag": "tab:pink",
           "truth": "black"}



def _save(fig, out: Path) -> None:
    """Save a figure as PNG under a temporary name, renamed only when complete."""
    from .io import atomic_binary

    with atomic_binary(out) as fh:
        fig.savefig(fh, dpi=110, format="png")

def active_window(shot: Shot, level: float = 0.01) -> tuple[float, float]:
    """Time span (ms) where some channel exceeds ``level`` of the peak voltage,
    padded by a fifth on each side."""
    ch = analyse_channels(shot)
    a = np.nanmax(np.abs(shot.voltage - ch.offset), axis=1)
    idx = np.flatnonzero(a > level * np.nanmax(a))
    t0, t1 = shot.time[idx[0]], shot.time[idx[-1]]
    pad = 0.2 * (t1 - t0)
    return 1e3 * (t0 - pad), 1e3 * (t1 + pad)


def _label_lines(ax) -> None:
    """Name each line where it is last visible, kept inside the axes and apart."""
    x0, x1 = ax.get_xlim()
    y0, y1 = ax.get_ylim()
    used: list[float] = []
    for line in ax.get_lines():
        if line.get_label().startswith("_"):      # axvline/axhline markers, unlabelled lines
            continue
        x, y = np.asarray(line.get_xdata(), float), np.asarray(line.get_ydata(), float)
        vis = np.flatnonzero(np.isfinite(y) & (x >= x0) & (x <= x1) & (y >= y0) & (y <= y1))
        if not vis.size:
            continue
        k = vis[-1]
        yy = float(y[k])
        step = 0.06 * (y1 - y0) * (1 if yy < 0.5 * (y0 + y1) else -1)
        for _ in range(20):                       # move away from labels already placed
            if not any(abs(yy - u) < 0.06 * (y1 - y0) for u in used):
                break
            yy += step
        used.append(yy)
        ax.annotate(line.get_label(), (x[k], yy), color=line.get_color(), fontsize=8, xytext=(3, 0),
                    textcoords="offset points", va="center", annotation_clip=False)


def plot_voltages(shot: Shot, path: str | Path) -> Path:
    """Every coil's voltage against time, one panel per coil axis (x, y, z)."""
    fig, axes = plt.subplots(3, 1, figsize=(9, 7.5), sharex=True, constrained_layout=True)
    t = shot.time * 1e3
    names = shot.coils.name
    for i, ax in enumerate(axes):
        cols = [c for c in range(len(shot.coils)) if np.argmax(np.abs(shot.coils.axis[c])) == i]
        for c in cols:
            ax.plot(t, shot.voltage[:, c] * 1e3, lw=0.8)
            k = int(np.nanargmax(np.abs(shot.voltage[:, c])))
            ax.annotate(names[c], (t[k], shot.voltage[k, c] * 1e3), fontsize=6, alpha=0.7)
        ax.set_ylabel(f"{'xyz'[i]}-axis coils (mV)")
        ax.grid(alpha=0.3)
    if shot.truth is not None and shot.entry_x is not None:
        for X, lab in ((shot.entry_x, "entry"), (shot.exit_x, "exit")):
            k = int(np.argmax(shot.truth[:, 0] >= X))
            for ax in axes:
                ax.axvline(t[k], color="0.4", ls="--", lw=0.8)
            axes[0].annotate(lab, (t[k], 1.0), xycoords=("data", "axes fraction"), fontsize=8, ha="left", va="top")
    axes[-1].set_xlabel("time (ms)")
    axes[-1].set_xlim(*active_window(shot))
    axes[0].set_title(f"{shot.source}: {len(shot.coils)} coil voltages")
    out = Path(path)
    _save(fig, out)
    plt.close(fig)
    return out


def plot_tracks(shot: Shot, tracks: list[Track], path: str | Path) -> Path:
    """Position error (or position, without truth) with +-2 sigma bands, per axis."""
    has_truth = shot.truth is not None
    fig, axes = plt.subplots(3, 1, figsize=(9, 7.5), sharex=True, constrained_layout=True)
    t = shot.time * 1e3
    for i, ax in enumerate(axes):
        for tr in tracks:
            ok = tr.valid
            col = COLOURS.get(tr.method)
            y = tr.state[:, i] - (shot.truth[:, i] if has_truth else 0.0)
            s = np.sqrt(np.abs(tr.covariance[:, i, i]))
            y = np.where(ok, y, np.nan) * 1e3
            s = np.where(ok, s, np.nan) * 1e3
            line, = ax.plot(t, y, lw=0.9, color=col, label=tr.method)
            ax.fill_between(t, y - 2 * s, y + 2 * s, color=line.get_color(), alpha=0.15, lw=0)
        ax.set_ylabel(f"{'xyz'[i]} {'error' if has_truth else 'position'} (mm)")
        ax.grid(alpha=0.3)
        if has_truth:
            box = np.all(np.abs(shot.truth[:, :3]) <= np.abs(shot.coils.position).max(axis=0), axis=1)
            finite = [np.nanpercentile(np.abs(np.where(tr.valid & box, tr.state[:, i] - shot.truth[:, i], np.nan)),
                                       99) for tr in tracks if (tr.valid & box).any()]
            if finite:
                lim = 3e3 * max(finite)
                ax.set_ylim(-lim, lim)
    axes[-1].set_xlabel("time (ms)")
    axes[-1].set_xlim(*active_window(shot))
    for ax in axes:
        _label_lines(ax)
    axes[0].set_title(f"{shot.source}: {'position error' if has_truth else 'position'}, bands +-2 sigma")
    out = Path(path)
    _save(fig, out)
    plt.close(fig)
    return out


ANGLE_UNITS = "deg"


def _window_limits(t: np.ndarray, ys: list[np.ndarray], window: tuple[float, float], pad: float = 0.08
                   ) -> tuple[float, float] | None:
    """y limits covering the curves (not their bands) inside the time window."""
    inside = (t >= window[0]) & (t <= window[1])
    vals = np.concatenate([y[inside][np.isfinite(y[inside])] for y in ys]) if ys else np.array([])
    if not vals.size:
        return None
    lo, hi = float(vals.min()), float(vals.max())
    span = max(hi - lo, 1e-9 * max(abs(lo), abs(hi), 1.0), 1e-6)
    return lo - pad * span, hi + pad * span


def _bands(ax, t: np.ndarray, curves: list[tuple], window: tuple[float, float]) -> None:
    """+-2 sigma bands: filled for the tighter tracks, outlined (thin dotted
    edges) for a track whose median band is three times the tightest's, so a
    loose baseline does not bury the others."""
    inside = (t >= window[0]) & (t <= window[1])
    width = [np.nanmedian(s[inside]) if np.isfinite(s[inside]).any() else np.inf for _, _, s in curves]
    tight = min(width) if width else np.inf
    for (line, y, s), w in zip(curves, width):
        col = line.get_color()
        if w > 3.0 * tight:
            for edge in (y - 2 * s, y + 2 * s):
                ax.plot(t, edge, color=col, lw=0.6, ls=":", label="_band")
        else:
            ax.fill_between(t, y - 2 * s, y + 2 * s, color=col, alpha=0.18, lw=0)


def _events(ax, tracks: list[Track]) -> None:
    """Dotted vertical lines at each track's plane crossings."""
    for tr in tracks:
        for ev in tr.events.values():
            ax.axvline(ev["time"] * 1e3, color=COLOURS.get(tr.method, "0.5"), ls=":", lw=0.8)


def _mark_planes(ax, shot: Shot, tracks: list[Track]) -> None:
    """Name the target planes at the top of the panel, once."""
    for name in ("entry", "exit"):
        times = [tr.events[name]["time"] for tr in tracks if name in tr.events]
        if times:
            ax.annotate(name, (1e3 * float(np.median(times)), 1.0), xycoords=("data", "axes fraction"),
                        fontsize=8, ha="center", va="bottom", color="0.3")


def plot_positions(shot: Shot, tracks: list[Track], path: str | Path) -> Path:
    """Position components against time, +-2 sigma bands, the truth dashed,
    the target planes (horizontal on x) and each track's crossings dotted."""
    fig, axes = plt.subplots(3, 1, figsize=(9, 8), sharex=True, constrained_layout=True)
    t = shot.time * 1e3
    win = active_window(shot)
    reach = 1.1 * float(np.max(np.abs(shot.coils.position[:, 0])))
    for i, ax in enumerate(axes):
        curves = []   # for the y limits: y and z only where the projectile is along the array
        bands: list[tuple] = []
        for tr in tracks:
            y = np.where(tr.valid, tr.state[:, i], np.nan) * 1e3
            s = np.where(tr.valid, np.sqrt(np.abs(tr.covariance[:, i, i])), np.nan) * 1e3
            line, = ax.plot(t, y, lw=1.0, color=COLOURS.get(tr.method), label=tr.method)
            bands.append((line, y, s))
            curves.append(y if i == 0 else np.where(np.abs(tr.state[:, 0]) <= reach, y, np.nan))
        if shot.truth is not None:
            y = shot.truth[:, i] * 1e3
            ax.plot(t, y, color="black", ls="--", lw=0.8, label="truth")
            curves.append(y if i == 0 else np.where(np.abs(shot.truth[:, 0]) <= reach, y, np.nan))
        _bands(ax, t, bands, win)
        if i == 0:
            for X in (shot.entry_x, shot.exit_x):
                if X is not None:
                    ax.axhline(X * 1e3, color="0.5", lw=0.6)
        lim = _window_limits(t, curves, win)
        if lim:
            ax.set_ylim(*lim)
        _events(ax, tracks)
        ax.set_ylabel(f"{'xyz'[i]} (mm)")
        ax.grid(alpha=0.3)
    axes[1].annotate("y and z limits: where the projectile is along the array", (0.01, 0.02),
                     xycoords="axes fraction", fontsize=7, color="0.4")
    axes[-1].set_xlim(*win)
    axes[-1].set_xlabel("time (ms)")
    for ax in axes:
        _label_lines(ax)
    _mark_planes(axes[0], shot, tracks)
    axes[0].set_title(f"{shot.source}: position, bands +-2 sigma", pad=14)
    out = Path(path)
    _save(fig, out)
    plt.close(fig)
    return out


def plot_angles(shot: Shot, tracks: list[Track], path: str | Path) -> Path:
    """The six derived angles against time with +-2 sigma bands (truth dashed)."""
    from .angles import derived_angles
    from .data import ANGLE_NAMES

    fig, axes = plt.subplots(3, 2, figsize=(11, 8), sharex=True, constrained_layout=True)
    t = shot.time * 1e3
    win = active_window(shot)
    truth = derived_angles(shot.truth, shot.nose_sign) if shot.truth is not None else None
    for ax, name in zip(axes.T.ravel(), ANGLE_NAMES):
        curves, bands = [], []
        for tr in tracks:
            y, s = tr.angles[name], tr.angles_std[name]
            line, = ax.plot(t, y, lw=1.0, color=COLOURS.get(tr.method), label=tr.method)
            bands.append((line, y, s))
            curves.append(y)
        _bands(ax, t, bands, win)
        if truth is not None:
            ax.plot(t, truth[name], color="black", ls="--", lw=0.8, label="truth")
            curves.append(truth[name])
        lim = _window_limits(t, curves, win, pad=0.25)
        if lim:
            ax.set_ylim(*lim)
        _events(ax, tracks)
        ax.set_ylabel(f"{name.replace('_', ' ')} ({ANGLE_UNITS})")
        ax.grid(alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlim(*win)
        ax.set_xlabel("time (ms)")
    for ax in axes.ravel():
        _label_lines(ax)
    fig.suptitle(f"{shot.source}: attitude, bands +-2 sigma; dotted: target planes")
    out = Path(path)
    _save(fig, out)
    plt.close(fig)
    return out


def voltage_residuals(shot: Shot, track: Track, ch=None) -> np.ndarray:
    """(N, C) measured minus predicted voltage over the channel noise (NaN
    where the track is invalid or the sample missing); ``ch``: the shot's
    channel analysis, if the caller has it."""
    from .physics import voltages_fast

    ch = analyse_channels(shot) if ch is None else ch
    res = np.full(shot.voltage.shape, np.nan)
    ok = track.valid
    if ok.any():
        pred = voltages_fast(track.state[ok], shot.coils.position, shot.coils.axis, shot.coils.sensitivity)
        res[ok] = (shot.voltage[ok] - ch.offset - pred) / ch.noise
    return res


def plot_residuals(shot: Shot, tracks: list[Track], path: str | Path, clip: float = 5.0) -> Path:
    """Per-coil voltage residuals of each track, in noise deviations, as a
    coil x time map (white = no residual, red/blue = +-``clip`` or beyond)."""
    fig, axes = plt.subplots(len(tracks), 1, figsize=(9, 1.0 + 2.6 * len(tracks)), sharex=True,
                             constrained_layout=True, squeeze=False)
    t = shot.time * 1e3
    win = active_window(shot)
    names = shot.coils.name
    ch = analyse_channels(shot)
    im = None
    for ax, tr in zip(axes[:, 0], tracks):
        res = voltage_residuals(shot, tr, ch)
        im = ax.imshow(res.T, aspect="auto", origin="lower", cmap="RdBu_r", vmin=-clip, vmax=clip,
                       extent=(t[0], t[-1], -0.5, len(names) - 0.5), interpolation="nearest")
        step = max(1, len(names) // 15)
        ax.set_yticks(range(0, len(names), step), [names[c] for c in range(0, len(names), step)], fontsize=7)
        rms = float(np.sqrt(np.nanmean(res ** 2))) if np.isfinite(res).any() else float("nan")
        ax.set_title(f"{tr.method}: voltage residual, RMS {rms:.2f} noise deviations", fontsize=9)
        ax.set_ylabel("coil")
    axes[-1, 0].set_xlim(*win)
    axes[-1, 0].set_xlabel("time (ms)")
    if im is not None:
        fig.colorbar(im, ax=axes[:, 0], label="(measured - predicted) / noise sigma", shrink=0.8)
    out = Path(path)
    _save(fig, out)
    plt.close(fig)
    return out


def plot_deceleration(shot: Shot, tracks: list[Track], path: str | Path) -> Path | None:
    """Deceleration ``-a_x`` against time around the target, +-2 sigma bands,
    each track's fitted drag law ``c0 + c2 v^2`` (on its own speeds) dashed,
    the truth (from the truth velocities) in black; None when no track has
    an acceleration."""
    have = [tr for tr in tracks if tr.acceleration is not None]
    if not have:
        return None
    fig, ax = plt.subplots(1, 1, figsize=(9, 4.2), constrained_layout=True)
    t = shot.time * 1e3
    curves = []
    for tr in have:
        col = COLOURS.get(tr.method)
        y = np.where(tr.valid, -tr.acceleration[:, 0], np.nan)
        s = np.where(tr.valid, tr.acceleration_std[:, 0], np.nan)
        line, = ax.plot(t, y, lw=0.9, color=col, label=tr.method)
        curves.append((line, y, s))
        m = tr.mechanics
        if m:
            sp = np.linalg.norm(tr.state[:, 3:6], axis=1)
            t0 = tr.events.get("entry", {}).get("time", np.nan)
            t1 = tr.events.get("exit", {}).get("time", np.inf)
            law = np.where(tr.valid & (shot.time > t0) & (shot.time < t1),
                           m["c0"] + m["c2"] * sp ** 2, np.nan) * tr.state[:, 3] / np.maximum(sp, 1e-300)
            ax.plot(t, law, color=line.get_color(), ls="--", lw=0.8, label="_law")
    if shot.truth is not None:
        ax.plot(t, -np.gradient(shot.truth[:, 3], shot.time), color="black", ls="--", lw=0.8, label="truth")
    times = [tr.events[e]["time"] * 1e3 for tr in have for e in ("entry", "exit") if e in tr.events]
    if times:
        span = max(max(times) - min(times), 0.2)
        window = (min(times) - 0.3 * span, max(times) + 0.3 * span)
    else:
        window = active_window(shot)
    ax.set_xlim(*window)
    lim = _window_limits(t, [c[1] for c in curves], window)
    if lim:
        ax.set_ylim(*lim)
    _bands(ax, t, curves, window)
    _events(ax, have)
    _mark_planes(ax, shot, have)
    ax.set_xlabel("time (ms)")
    ax.set_ylabel("deceleration -a_x (m/s^2)")
    ax.grid(alpha=0.3)
    _label_lines(ax)
    ax.set_title(f"{shot.source}: deceleration, bands +-2 sigma, fitted drag law dashed")
    out = Path(path)
    _save(fig, out)
    plt.close(fig)
    return out
