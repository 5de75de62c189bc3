"""The interactive report: one self-contained HTML page (plotly, its
JavaScript inlined, no network needed) with zoomable traces and +-2 sigma
bands: position, velocity and the derived angles of every track, the truth
when known, and the coil voltages.  ``magfilter report ... --interactive``
writes it as ``report_interactive.html`` beside the static report.

Traces longer than ``MAX_POINTS`` are thinned to every k-th sample (the page
says so) to keep the page responsive.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .data import ANGLE_NAMES, MagfilterError, Shot, Track

MAX_POINTS = 4000
COLOURS = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b", "#e377c2")


def _band(go, t, y, s, colour, name, row, fig, show):
    ok = np.isfinite(y) & np.isfinite(s)
    tt, lo, hi = t[ok], (y - 2 * s)[ok], (y + 2 * s)[ok]
    fig.add_trace(go.Scatter(x=np.r_[tt, tt[::-1]], y=np.r_[hi, lo[::-1]], fill="toself", fillcolor=colour,
                             opacity=0.2, line={"width": 0}, hoverinfo="skip", name=f"{name} +-2 sigma",
                             legendgroup=name, showlegend=show), row=row, col=1)
    fig.add_trace(go.Scatter(x=t, y=y, mode="lines", line={"color": colour, "width": 1.2}, name=name,
                             legendgroup=name, showlegend=show), row=row, col=1)


def write_interactive(shot: Shot, tracks: list[Track], path: str | Path) -> Path:
    """Write the interactive page to ``path``; returns it."""
    try:
        import plotly.graph_objects as go
        from plotly.subplots import make_subplots
    except ImportError:
        raise MagfilterError(str(path), "--interactive", "needs plotly: pip install 'magfilter[interactive]'") from None
    from .io import atomic_text

    n = shot.n_samples
    step = max(1, -(-n // MAX_POINTS))
    idx = np.arange(0, n, step)
    t = shot.time[idx] * 1e3
    rows = [("x (mm)", 0, 1e3), ("y (mm)", 1, 1e3), ("z (mm)", 2, 1e3), ("vx (m/s)", 3, 1.0),
            ("vy (m/s)", 4, 1.0), ("vz (m/s)", 5, 1.0)]
    angles = [a for a in ANGLE_NAMES if all(a in tr.angles for tr in tracks)]
    titles = [r[0] for r in rows] + [f"{a.replace('_', ' ')} (deg)" for a in angles] + ["coil voltages (mV)"]
    fig = make_subplots(rows=len(titles), cols=1, shared_xaxes=True, subplot_titles=titles, vertical_spacing=0.012)
    for j, tr in enumerate(tracks):
        c = COLOURS[j % len(COLOURS)]
        ok = tr.valid[idx]
        for r, (_, i, f) in enumerate(rows):
            y = np.where(ok, tr.state[idx, i], np.nan) * f
            s = np.where(ok, np.sqrt(np.abs(tr.covariance[idx, i, i])), np.nan) * f
            _band(go, t, y, s, c, tr.method, r + 1, fig, r == 0)
        for r, a in enumerate(angles):
            y = np.where(ok, tr.angles[a][idx], np.nan)
            s = np.where(ok, tr.angles_std[a][idx], np.nan)
            _band(go, t, y, s, c, tr.method, len(rows) + r + 1, fig, False)
    if shot.truth is not None:
        from .angles import derived_angles

        for r, (_, i, f) in enumerate(rows):
            fig.add_trace(go.Scatter(x=t, y=shot.truth[idx, i] * f, mode="lines", name="truth", legendgroup="truth",
                                     line={"color": "black", "dash": "dash", "width": 1}, showlegend=r == 0),
                          row=r + 1, col=1)
        try:
            ta = derived_angles(shot.truth[idx], shot.nose_sign)
        except Exception:  # the truth's angles are a nicety; never fail the page on them
            ta = {}
        for r, a in enumerate(angles):
            if a in ta:
                fig.add_trace(go.Scatter(x=t, y=np.asarray(ta[a]), mode="lines", name="truth", legendgroup="truth",
                                         line={"color": "black", "dash": "dash", "width": 1}, showlegend=False),
                              row=len(rows) + r + 1, col=1)
    for c, name in enumerate(shot.coils.name):
        fig.add_trace(go.Scatter(x=t, y=shot.voltage[idx, c] * 1e3, mode="lines", name=name, line={"width": 0.8},
                                 legendgroup="coils", showlegend=False, hovertemplate=f"{name}: %{{y:.4g}} mV"),
                      row=len(titles), col=1)
    fig.update_xaxes(title_text="time (ms)", row=len(titles), col=1)
    note = (f"every {step}th sample shown" if step > 1 else "every sample shown")
    fig.update_layout(height=230 * len(titles), title=f"magfilter: {shot.source} ({note}; bands +-2 sigma; "
                      "drag to zoom, double-click to reset)", hovermode="x unified", template="plotly_white")
    page = fig.to_html(include_plotlyjs=True, full_html=True, div_id="magfilter-report")
    with atomic_text(path) as fh:
        fh.write(page)
    return Path(path)
