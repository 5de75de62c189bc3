"""Matplotlib figures of shots and tracks (PNG), readable without a legend hunt:
labelled axes with units, lines labelled where they end, time limits set to
where the projectile is near the array."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .data import Shot, Track  # noqa: E402
from .preprocess import analyse_channels  # noqa: E402

COLOURS = {"pointwise": "tab:orange", "twosample": "tab:brown", "polynomial": "tab:purple",
           "ukf": "tab:blue", "rts": "tab:green", "graph": "tab:red", "fixedlag": "tab:pink",
           "truth": "black"}


def active_window(shot: Shot, level: float = 0.01) -> tuple[float, float]:
    """Time span (ms) where some channel exceeds ``level`` of the peak voltage,
    padded by a fifth on each side."""
    ch = analyse_channels(shot, polarity=False)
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
        x, y = line.get_xdata(), line.get_ydata()
        vis = np.flatnonzero(np.isfinite(y) & (x >= x0) & (x <= x1) & (y >= y0) & (y <= y1))
        if not vis.size:
            continue
        k = vis[-1]
        yy = float(y[k])
        while any(abs(yy - u) < 0.06 * (y1 - y0) for u in used):
            yy += 0.06 * (y1 - y0) * (1 if yy < 0.5 * (y0 + y1) else -1)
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
    fig.savefig(out, dpi=110)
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
            col = COLOURS.get(tr.method, None)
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
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
