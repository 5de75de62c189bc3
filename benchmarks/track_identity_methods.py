"""Tracks of two trees compared to the bit: run with one tree on
``PYTHONPATH`` to save its tracks, then compare two saved files.

    python benchmarks/track_identity_methods.py save OUT.npz [--methods rts,graph,fixedlag,ukf]
    python benchmarks/track_identity_methods.py compare A.npz B.npz [LABEL_A LABEL_B]

The shots: sand_target at 0.1 % (the tests' ``sand_shot``) and
straight_yaw at 1 %, seed 1 (tests/test_stream.py's).  Per shot and
method: whether the states, covariances and valid flags are identical
(``np.array_equal``, NaN equal), the largest covariance change where not
(in the scale of the entry's stds, ``|dP_ij| / sqrt(P_ii P_jj)``), and the
info keys added, removed or changed (timings, ``*_seconds``, left out).
"""

from __future__ import annotations

import sys
import warnings

import numpy as np
from provenance import commit as provenance_commit

SHOTS = (("sand_target", 0.001, None), ("straight_yaw", 0.01, 1))


def save(out: str, methods: list[str]) -> None:
    from magfilter.estimators import run_method
    from magfilter.scenario import load_scenario, simulate

    warnings.simplefilter("ignore")
    arrays: dict[str, np.ndarray] = {"commit": np.array(provenance_commit())}
    for name, noise, seed in SHOTS:
        shot = simulate(load_scenario(name), noise=noise, seed=seed)
        for m in methods:
            tr = run_method(shot, m)
            key = f"{name}|{noise:g}|{m}"
            arrays[key + "|state"], arrays[key + "|cov"], arrays[key + "|valid"] = tr.state, tr.covariance, tr.valid
            arrays[key + "|info"] = np.array(repr(sorted((k, repr(v)) for k, v in tr.info.items())))
    np.savez(out, **arrays)


def compare(a: str, b: str, labels: list[str]) -> None:
    import ast

    fa, fb = np.load(a), np.load(b)
    la, lb = labels if len(labels) == 2 else (str(fa["commit"]), str(fb["commit"]))
    print(f"# track_identity_methods.py: {la} against {lb}")
    print("| shot | method | states | covariances (largest change / std scale) | valid | info keys added / removed / "
          "changed |")
    print("|---|---|---|---|---|---|")
    for key in sorted({k.rsplit("|", 1)[0] for k in fa.files if k != "commit"}):
        if key + "|state" not in fb.files:
            continue
        same = [np.array_equal(fa[f"{key}|{f}"], fb[f"{key}|{f}"], equal_nan=True) for f in ("state", "cov", "valid")]
        ca, cb = fa[key + "|cov"], fb[key + "|cov"]
        with np.errstate(all="ignore"):
            # the change in the scale of the entry's stds (sqrt(P_ii P_jj))
            d = np.sqrt(np.abs(np.einsum("nii->ni", ca)))
            rel = np.nanmax(np.abs(cb - ca) / (d[:, :, None] * d[:, None, :])) if not same[1] else 0.0
        ia, ib = (dict(ast.literal_eval(str(f[key + "|info"]))) for f in (fa, fb))
        added, removed = sorted(set(ib) - set(ia)), sorted(set(ia) - set(ib))
        changed = sorted(k for k in set(ia) & set(ib) if ia[k] != ib[k] and not k.endswith("_seconds"))
        shot, noise, method = key.split("|")
        print(f"| {shot} {noise} | {method} | {same[0]} | {same[1]}{'' if same[1] else f' ({rel:.3g})'} | {same[2]} | "
              f"{', '.join(added) or '-'} / {', '.join(removed) or '-'} / {', '.join(changed) or '-'} |")


if __name__ == "__main__":
    if sys.argv[1] == "save":
        ms = sys.argv[sys.argv.index("--methods") + 1].split(",") if "--methods" in sys.argv else \
            ["rts", "graph", "fixedlag", "ukf"]
        save(sys.argv[2], ms)
    else:
        compare(sys.argv[2], sys.argv[3], sys.argv[4:6])
