"""z RMS, 95 % coverage and error RMS per cell and method of benchmarks/mechanics.py rows (issue 14, session 19).

Usage::

    python benchmarks/mechanics_z.py ROWS.json [...]

Prints a markdown table: per (scenario, layout, noise, method) the z RMS
and the 95 % coverage (|z| < 1.96) of c0, c2, the entry and exit speed, the
law's depth and the track's depth, c2's relative error RMS and the depths'
error RMS against their median std.
"""

from __future__ import annotations

import json
import sys

import numpy as np

KEYS = ("c0", "c2", "entry_speed", "exit_speed", "penetration_depth", "track_depth")


def errors(rows: list[dict], k: str) -> tuple[np.ndarray, np.ndarray]:
    """The rows' errors of ``k`` against the truth and its reported std."""
    e = np.array([r.get(k, np.nan) - r.get(k + "_truth", np.nan) for r in rows], float)
    s = np.array([r.get(k + "_std", np.nan) for r in rows], float)
    return e, s


def millimetres(rows: list[dict], k: str) -> str:
    """``error RMS / median std`` in mm, or ``-``."""
    e, s = errors(rows, k)
    if not np.isfinite(e).any():
        return "-"
    return f"{1e3 * np.sqrt(np.nanmean(e ** 2)):.3f} / {1e3 * np.nanmedian(s):.3f}"


def table(rows: list[dict]) -> str:
    """The markdown table (module docstring)."""
    groups: dict = {}
    for r in rows:
        groups.setdefault((r["scenario"], r["layout"], r["noise"], r["method"]), []).append(r)
    out = ["| cell | method | shots (seeds) | q_dipole median | z RMS " + " / ".join(KEYS) + " | 95 % covered "
           + " / ".join(KEYS) + " | c2 rel. err RMS | law's depth err RMS / std median (mm) | track's depth err RMS "
           "/ std median (mm) |", "|---|---|---|---|---|---|---|---|---|"]
    for (scen, lay, noise, method), g in groups.items():
        zs, cover = [], []
        for k in KEYS:
            e, s = errors(g, k)
            ok = np.isfinite(e) & np.isfinite(s) & (s > 0)
            if not ok.any():
                zs.append("-")
                cover.append("-")
                continue
            z = e[ok] / s[ok]
            zs.append(f"{np.sqrt(np.mean(z ** 2)):.2f}")
            cover.append(f"{int(np.sum(np.abs(z) < 1.96))}/{int(ok.sum())}")
        c2e = np.array([(r["c2"] - r["c2_truth"]) / r["c2_truth"] for r in g])
        seeds = sorted(r["seed"] for r in g)
        out.append(f"| {scen} {lay} {noise:g} | {method} | {len(g)} (s{seeds[0]}-{seeds[-1]}) | "
                   f"{np.median([r['q_dipole'] for r in g]):.3g} | " + " / ".join(zs) + " | " + " / ".join(cover)
                   + f" | {100 * np.sqrt(np.nanmean(c2e ** 2)):.1f} % | {millimetres(g, 'penetration_depth')} | "
                   f"{millimetres(g, 'track_depth')} |")
    return "\n".join(out)


def main(argv: list[str]) -> int:
    rows = [r for f in argv for r in json.loads(open(f).read())]
    print(table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
