"""Products for people: text summaries of shots and tracks, and the shot
report (figures and one self-contained HTML page)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .data import ANGLE_NAMES, Shot, Track
from .health import channels_of


def describe_shot(shot: Shot) -> str:
    """A readable summary of a shot: samples, rate, coils, peak voltages,
    pre-trigger noise, target planes and whether truth is present."""
    import warnings

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        ch = channels_of(shot)
        from .plausibility import shot_warnings

        for text in shot_warnings(shot, ch):
            warnings.warn(text, stacklevel=2)
    v = shot.voltage
    n, c = v.shape
    peak = np.nanmax(np.abs(v - ch.offset), axis=0)
    missing = (~np.isfinite(v)).sum(axis=0)
    lines = [f"shot {shot.source}",
             f"  samples      {n} over {(shot.time[-1] - shot.time[0]) * 1e3:.3f} ms "
             f"at {shot.sample_rate / 1e3:.4g} kHz",
             f"  coils        {c} on {len(np.unique(shot.coils.sensor))} sensors",
             f"  pre-trigger  {ch.n_pretrigger} samples (signal rises at sample {ch.trigger})",
             f"  peak |V|     {np.nanmax(peak) * 1e3:.4g} mV (channel {shot.coils.name[int(np.nanargmax(peak))]}),"
             f" smallest channel peak {np.nanmin(peak) * 1e3:.4g} mV",
             f"  noise        {np.nanmedian(ch.noise_pretrigger) * 1e6:.4g} uV median per channel from the "
             f"pre-trigger samples (range {np.nanmin(ch.noise_pretrigger) * 1e6:.3g}-"
             f"{np.nanmax(ch.noise_pretrigger) * 1e6:.3g} uV)"
             + ("" if shot.noise_std is None else
                f"; /noise_std says {np.median(shot.noise_std) * 1e6:.4g} uV"),
             f"  missing      {int(missing.sum())} NaN samples in {int((missing > 0).sum())} channels",
             "  target       " + (f"entry_x {shot.entry_x:g} m, exit_x {shot.exit_x:g} m"
                                  if shot.entry_x is not None else "none"),
             f"  nose_sign    {shot.nose_sign:+g}",
             f"  truth        {'present' if shot.truth is not None else 'absent'}"]
    for w in caught:
        lines.append(f"  warning      {w.message}")
    lines += channel_health(shot, ch)
    return "\n".join(lines)


def _longest_run(bad: np.ndarray) -> np.ndarray:
    """(C,) longest run of True down each column."""
    run = np.zeros(bad.shape[1], int)
    best = np.zeros(bad.shape[1], int)
    for row in bad:
        run = np.where(row, run + 1, 0)
        best = np.maximum(best, run)
    return best


def channel_health(shot: Shot, ch) -> list[str]:
    """The per-channel health table: offset and noise from the pre-trigger,
    peak, clipped samples, spikes, missing samples (longest run) and flags:
    ``DEAD`` (flat), ``FLIPPED`` (sign against the array-wide fit), ``GAIN?``
    (noise far from the array's for its stated gain: a gain or range slip),
    ``OFFSET`` (DC offset above three noise deviations; removed)."""
    v = shot.voltage
    peak = np.nanmax(np.abs(v - ch.offset), axis=0)
    nan = ~np.isfinite(v)
    nan_run = _longest_run(nan)
    from .plausibility import GAIN_FACTOR, noise_gain_ratio

    gain_off = noise_gain_ratio(shot, ch)
    gain_off = np.isfinite(gain_off) & ((gain_off > GAIN_FACTOR) | (gain_off < 1 / GAIN_FACTOR))
    rows = ["  channel health (offsets are removed; flagged samples and channels are masked)",
            f"    {'coil':<8}{'offset uV':>11}{'noise uV':>10}{'peak mV':>10}{'clipped':>9}{'spikes':>8}"
            f"{'NaN (run)':>12}  flags"]
    for c, name in enumerate(shot.coils.name):
        flags = [f for f, on in (("DEAD", ch.dead[c]), ("FLIPPED", ch.flipped[c] and not gain_off[c]),
                                 ("OFFSET", abs(ch.offset[c]) > 3 * ch.noise_pretrigger[c] and ch.n_pretrigger),
                                 ("GAIN?", gain_off[c]), ("CLIPPED", ch.saturated[:, c].any()),
                                 ("SPIKES", ch.spikes[:, c].any()), ("GAPS", nan[:, c].any())) if on]
        rows.append(f"    {name:<8}{ch.offset[c] * 1e6:>11.3g}{ch.noise_pretrigger[c] * 1e6:>10.3g}"
                    f"{peak[c] * 1e3:>10.4g}{int(ch.saturated[:, c].sum()):>9}{int(ch.spikes[:, c].sum()):>8}"
                    f"{f'{int(nan[:, c].sum())} ({int(nan_run[c])})':>12}  {' '.join(flags)}")
    return rows


def describe_track(track: Track) -> str:
    """A readable summary of a track: method, valid span, and events."""
    ok = track.valid
    lines = [f"track of {track.shot} by {track.method}",
             f"  samples      {ok.size}, {int(ok.sum())} valid"]
    if ok.any():
        t = track.time[ok]
        lines.append(f"  valid span   {t[0] * 1e3:.3f} to {t[-1] * 1e3:.3f} ms")
        pstd = np.sqrt(np.einsum("nii->ni", track.covariance[ok][:, :3, :3])) * 1e3
        lines.append(f"  position std median {np.median(pstd):.3g} mm")
    for k, v in track.info.items():
        if np.ndim(v) == 0:
            lines.append(f"  {k:<12} {v}")
    lines += describe_mechanics(track)
    for ev, a in track.events.items():
        lines.append(f"  {ev} at t = {a['time'] * 1e3:.4f} ms")
        for nm in ANGLE_NAMES:
            lines.append(f"    {nm:<16} {a[nm]:8.3f} +- {1.96 * a[nm + '_std']:.3f} deg (95 %)")
    return "\n".join(lines)


MECHANICS_ROWS = (("c0", "c0", "m/s^2"), ("c2", "c2", "1/m"), ("entry_speed", "entry speed", "m/s"),
                  ("exit_speed", "exit speed", "m/s"), ("deflection", "deflection", "deg"),
                  ("penetration_depth", "penetration depth", "m"),
                  ("track_depth", "track's depth at rest", "m"))


def describe_mechanics(track: Track) -> list[str]:
    """Lines of the track's acceleration and drag law (95 % intervals)."""
    lines = []
    if track.acceleration is not None and track.valid.any():
        s = track.acceleration_std[track.valid]
        lines.append(f"  acceleration std median {np.nanmedian(s):.4g} m/s^2 per component "
                     f"(peak |a| {np.nanmax(np.abs(track.acceleration[track.valid])):.4g} m/s^2)")
    m = track.mechanics
    if m:
        # a refused fit: no chi2/dof or correlation (NaN), and no depth from the law
        status = str(m.get("fit_status", "ok"))
        fitted = status.startswith("ok")
        head = f"  drag law     dv/dt = -(c0 + c2 v^2) over {m.get('samples', '?')} samples inside"
        chi2_dof, corr = m.get("chi2_dof", np.nan), m.get("c0_c2_corr", np.nan)
        if np.isfinite(chi2_dof):
            head += f" (chi2/dof {chi2_dof:.3g})"
        if np.isfinite(corr):
            head += f", c0-c2 correlation {corr:+.3f}"
        lines.append(head)
        for key, name, unit in MECHANICS_ROWS:
            if key in m and np.isfinite(m[key]):
                lines.append(f"    {name:<18} {m[key]:12.5g} +- {1.96 * m[key + '_std']:.3g} {unit} (95 %)")
        if not fitted:
            lines.append(f"    the law's fit {status}: no c0, c2, entry speed or depth from it")
        elif status != "ok":
            # a fit made again with c0, c2 >= 0 (mechanics.drag_law): say so
            lines.append(f"    the law's fit: {status}")
        if m.get("stopped_inside"):
            lines.append("    stopped inside the target (no exit crossing)"
                         + (": depth from the law" if fitted and np.isfinite(m.get("penetration_depth", np.nan))
                            else ""))
    return lines


def mechanics_table(shot: Shot, tracks: list[Track]) -> list[dict]:
    """Rows of the drag-law table: quantity, unit, truth (scenario attrs,
    ``truth_c0`` / ``truth_c2``, when known) and per method ``(value, half-width of the 95 % interval)``."""
    truth = {k: float(shot.attrs[f"truth_{k}"]) for k in ("c0", "c2") if f"truth_{k}" in shot.attrs}
    rows = []
    for key, name, unit in MECHANICS_ROWS:
        row = {"quantity": name, "unit": unit, "truth": truth.get(key)}
        for tr in tracks:
            m = tr.mechanics
            row[tr.method] = (m[key], 1.96 * m[key + "_std"]) if m and key in m and np.isfinite(m[key]) else None
        if any(row[tr.method] is not None for tr in tracks):
            rows.append(row)
    return rows


def event_table(shot: Shot, tracks: list[Track]) -> list[dict]:
    """Rows of the entry/exit table: event, quantity, truth (if known) and,
    per method, ``(value, half-width of the 95 % interval)``."""
    from .evaluate import truth_events

    truth = truth_events(shot) if shot.truth is not None else {}
    rows = []
    for ev in ("entry", "exit"):
        if not any(ev in tr.events for tr in tracks):
            continue
        for q in ("time",) + ANGLE_NAMES:
            row = {"event": ev, "quantity": q, "truth": truth.get(ev, {}).get(q)}
            for tr in tracks:
                e = tr.events.get(ev)
                std_key = "time_std" if q == "time" else q + "_std"
                row[tr.method] = None if e is None else (e[q], 1.96 * e.get(std_key, np.nan))
            rows.append(row)
    return rows


def _cell(v, q: str) -> str:
    if v is None:
        return "-"
    if isinstance(v, tuple):
        val, half = v
        return (f"{val * 1e3:.4f} &plusmn; {half * 1e3:.4f}" if q == "time" else f"{val:.3f} &plusmn; {half:.3f}")
    return f"{v * 1e3:.4f}" if q == "time" else f"{v:.3f}"


def write_report(shot: Shot, tracks: list[Track], out: str | Path, interactive: bool = False) -> Path:
    """Figures (PNG) and ``report.html`` (figures embedded) in folder ``out``.

    With ``interactive``, also ``report_interactive.html``
    (:func:`magfilter.interactive.write_interactive`), inside the same
    folder swap.

    The page has the shot's summary and channel health, each track's summary,
    the entry/exit table (95 % intervals, truth when known), and the figures:
    positions and angles with +-2 sigma bands, position errors (with truth),
    per-coil voltage residuals.

    Returns
    -------
    Path of the HTML page.
    """
    import matplotlib

    from .io import atomic_folder

    out = Path(out)
    # built under a temporary name and swapped in whole; names from the files
    # (coil names, sources) are drawn as they are, never parsed as mathtext
    with atomic_folder(out) as tmp, matplotlib.rc_context({"text.parse_math": False}):
        _fill_report(shot, tracks, tmp)
        if interactive:
            from .interactive import write_interactive

            write_interactive(shot, tracks, tmp / "report_interactive.html")
    return out / "report.html"


def _fill_report(shot: Shot, tracks: list[Track], out: Path) -> None:
    import base64
    import html

    from .plots import plot_angles, plot_deceleration, plot_positions, plot_residuals, plot_tracks

    figures = [("Position", plot_positions(shot, tracks, out / "positions.png")),
               ("Attitude", plot_angles(shot, tracks, out / "angles.png"))]
    if shot.truth is not None:
        figures.append(("Position error against the truth", plot_tracks(shot, tracks, out / "errors.png")))
    decel = plot_deceleration(shot, tracks, out / "deceleration.png")
    if decel is not None:
        figures.append(("Deceleration and the fitted drag law", decel))
    figures.append(("Voltage residuals per coil", plot_residuals(shot, tracks, out / "residuals.png")))
    methods = [tr.method for tr in tracks]
    rows = event_table(shot, tracks)
    parts = [f"<h1>magfilter report: {html.escape(shot.source)}</h1>",
             f"<p>Tracks: {', '.join(html.escape(m) for m in methods)}. Bands and intervals are from each "
             "method's own covariance: plots show &plusmn;2&sigma;, the table 95 % intervals "
             "(&plusmn;1.96&sigma;, crossing-time uncertainty included).</p>"]
    if rows:
        has_truth = any(r["truth"] is not None for r in rows)
        head = "<tr><th>event</th><th>quantity</th>" + ("<th>truth</th>" if has_truth else "") + "".join(
            f"<th>{html.escape(m)}</th>" for m in methods) + "</tr>"
        body = []
        for r in rows:
            unit = "ms" if r["quantity"] == "time" else "deg"
            cells = [f"<td>{r['event']}</td><td>{r['quantity'].replace('_', ' ')} ({unit})</td>"]
            if has_truth:
                cells.append(f"<td>{_cell(r['truth'], r['quantity'])}</td>")
            cells += [f"<td>{_cell(r[m], r['quantity'])}</td>" for m in methods]
            body.append("<tr>" + "".join(cells) + "</tr>")
        parts += ["<h2>Entry and exit (95 % intervals)</h2>", f"<table>{head}{''.join(body)}</table>"]
    else:
        parts.append("<p>No target planes crossed (the shot has no entry_x / exit_x, or no track crosses them).</p>")
    mrows = mechanics_table(shot, tracks)
    if mrows:
        mm = [tr.method for tr in tracks if tr.mechanics]
        has_truth = any(r["truth"] is not None for r in mrows)
        head = "<tr><th>quantity</th>" + ("<th>truth</th>" if has_truth else "") + "".join(
            f"<th>{html.escape(m)}</th>" for m in mm) + "</tr>"
        body = "".join(
            "<tr><td>" + html.escape(f"{r['quantity']} ({r['unit']})") + "</td>"
            + ((f"<td>{r['truth']:.5g}</td>" if r["truth"] is not None else "<td>-</td>") if has_truth else "")
            + "".join("<td>-</td>" if r.get(m) is None else f"<td>{r[m][0]:.5g} &plusmn; {r[m][1]:.3g}</td>"
                      for m in mm) + "</tr>" for r in mrows)
        parts += ["<h2>Drag law inside the target: dv/dt = -(c0 + c2 v&sup2;) (95 % intervals)</h2>",
                  f"<table>{head}{body}</table>"]
    for title, path in figures:
        data = base64.b64encode(Path(path).read_bytes()).decode()
        parts += [f"<h2>{html.escape(title)}</h2>", f'<img alt="{html.escape(title)}" src="data:image/png;base64,{data}">']
    auto = [(tr.method, k, v) for tr in tracks for k, v in tr.info.items() if k.startswith("auto_") and np.ndim(v) == 0]
    if auto:   # every automatic decision, as the track attrs state it
        parts += ["<h2>Automatic decisions</h2>", "<table><tr><th>method</th><th>decision</th><th>value</th></tr>"
                  + "".join(f"<tr><td>{html.escape(m)}</td><td>{html.escape(k[5:])}</td>"
                            f"<td style='text-align:left'>{html.escape(str(v))}</td></tr>" for m, k, v in auto)
                  + "</table>"]
    parts += ["<h2>Shot</h2>", f"<pre>{html.escape(describe_shot(shot))}</pre>", "<h2>Tracks</h2>"]
    parts += [f"<pre>{html.escape(describe_track(tr))}</pre>" for tr in tracks]
    page = ("<!DOCTYPE html><html><head><meta charset='utf-8'><title>magfilter report</title><style>"
            "body{font-family:sans-serif;max-width:1150px;margin:1em auto;padding:0 1em}"
            "table{border-collapse:collapse}td,th{border:1px solid #bbb;padding:3px 8px;text-align:right}"
            "img{max-width:100%}pre{background:#f6f6f6;padding:6px;overflow-x:auto;font-size:12px}"
            "</style></head><body>" + "\n".join(parts) + "</body></html>\n")
    (out / "report.html").write_text(page, encoding="utf-8")
