"""Where the causal methods lose their position coverage on tumbling late 1 %
(issue #11; hard_records' shots, ``make_shot("tumbling", "late", FAULT, NOISE,
SEED)``): per shot and method (fixedlag and rts share the whole-record filter
run and its batch start; ukf is the causal Tracker with its own start), the
start sample, the start's NEES against the truth there (12 states, and by
block: position, velocity, moment, moment rate; chi-square(3)'s 97.5 % point
9.35, chi-square(12)'s 23.3) and its position error and std, then the 95 %
position coverage inside the array over the stretches: the first 60 samples
after the start, the 60 samples each side of the fastest rotation, and the
rest; and the median block NEES over the array samples after the start.  For
the whole-record filter the same figures are given of the forward filter
itself (``filter``, before the lag), so the smoother's part and the filter's
are apart.

    python benchmarks/tumbling_late_nees.py [--seeds 0-5] [--faults clean,offsets] [--noise 0.01]
        [--methods fixedlag,rts,ukf] [--config JSON] [--samples]

``--samples``: per shot, the filter's position NEES and block NEES every 8
samples from the start to the array's end (where the coverage is lost).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import warnings

import numpy as np
from provenance import commit as provenance_commit

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from hard_records import make_shot

BLOCKS = {"pos": slice(0, 3), "vel": slice(3, 6), "mom": slice(6, 9), "rate": slice(9, 12)}
HEAD = 60
"""Samples after the start, and each side of the fastest rotation, whose coverage is given apart."""
CHI3_95 = 7.8147


def block_nees(err: np.ndarray, cov: np.ndarray, sl: slice) -> np.ndarray:
    """(N,) NEES of the rows of ``err`` (N, 12) in the block ``sl`` (NaN where not finite)."""
    e = err[:, sl]
    c = cov[:, sl, sl]
    out = np.full(e.shape[0], np.nan)
    ok = np.all(np.isfinite(e), axis=1) & np.all(np.isfinite(c), axis=(1, 2))
    out[ok] = np.einsum("ni,ni->n", e[ok], np.linalg.solve(c[ok], e[ok, :, None])[..., 0])
    return out


def fastest(shot) -> int:
    """The sample of the moment's fastest rotation."""
    m = shot.truth[:, 6:9]
    u = m / np.linalg.norm(m, axis=1, keepdims=True)
    rate = np.linalg.norm(np.gradient(u, shot.time, axis=0), axis=1)
    return int(np.argmax(rate))


def figures(shot, x: np.ndarray, p: np.ndarray, valid: np.ndarray, k: int) -> dict:
    """The row's figures for estimates ``x``, ``p`` valid on ``valid``, started at ``k``."""
    from magfilter.evaluate import array_region

    region = array_region(shot)
    err = x - shot.truth
    ok = region & valid & np.all(np.isfinite(x), axis=1)
    idx = np.flatnonzero(ok)
    nb = {b: block_nees(err, p, sl) for b, sl in BLOCKS.items()}
    kf = fastest(shot)
    head = idx[(idx >= k) & (idx < k + HEAD)]
    fast = idx[np.abs(idx - kf) < HEAD]
    rest = np.setdiff1d(idx, np.concatenate([head, fast]))
    cov = lambda s: float(np.mean(nb["pos"][s] < CHI3_95)) if s.size else np.nan  # noqa: E731
    after = idx[idx >= k]
    e12 = block_nees(err[k:k + 1], p[k:k + 1], slice(0, 12))[0] if 0 <= k < shot.n_samples else np.nan
    return {"k": k, "kf": kf, "region": (int(np.flatnonzero(region)[0]), int(np.flatnonzero(region)[-1])),
            "nees12": e12, "start": {b: nb[b][k] for b in BLOCKS},
            "err_mm": 1e3 * err[k, :3], "std_mm": 1e3 * np.sqrt(np.diag(p[k])[:3]),
            "cov": float(np.mean(nb["pos"][idx] < CHI3_95)) if idx.size else np.nan,
            "rmse": 1e3 * float(np.sqrt(np.mean(np.sum(err[idx, :3] ** 2, axis=1)))) if idx.size else np.nan,
            "valid": idx.size / max(int(region.sum()), 1),
            "head": cov(head), "fast": cov(fast), "rest": cov(rest),
            "med": {b: float(np.nanmedian(nb[b][after])) if after.size else np.nan for b in BLOCKS},
            "nb": nb, "idx": idx}


class Capture:
    """The whole-record filter run of the last :func:`trajectory.filter_shot` call (shared by rts and fixedlag)."""

    def __init__(self) -> None:
        from magfilter.estimators import trajectory, ukf

        self.mods, self.orig, self.key, self.value = (trajectory, ukf), trajectory.filter_shot, None, None

    def __enter__(self) -> Capture:
        def shared(shot, cfg, progress=False, ch=None, ch_info=None, consider=False):
            key = (id(shot), repr(cfg), consider)   # (consider: the start's sensitivity in the run)
            if key != self.key:
                self.key, self.value = key, self.orig(shot, cfg, progress, ch, ch_info, consider)
            return self.value

        for m in self.mods:
            m.filter_shot = shared
        return self

    def __exit__(self, *exc) -> None:
        for m in self.mods:
            m.filter_shot = self.orig


def row(label: str, f: dict) -> str:
    s = f["start"]
    return (f"| {label} | {f['k']} | {f['rmse']:.3g} | {f['cov']:.2f} | {f['valid']:.2f} | {f['nees12']:.1f} | "
            + " / ".join(f"{s[b]:.1f}" for b in BLOCKS) + " | "
            + ", ".join(f"{v:+.1f}" for v in f["err_mm"]) + " | " + ", ".join(f"{v:.1f}" for v in f["std_mm"])
            + f" | {f['head']:.2f} / {f['fast']:.2f} / {f['rest']:.2f} | "
            + " / ".join(f"{f['med'][b]:.1f}" for b in BLOCKS) + " |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0-5")
    ap.add_argument("--faults", default="clean,offsets")
    ap.add_argument("--noise", type=float, default=0.01)
    ap.add_argument("--methods", default="fixedlag,rts,ukf")
    ap.add_argument("--config", default="{}")
    ap.add_argument("--samples", action="store_true")
    args = ap.parse_args()
    from magfilter.estimators import run_method

    warnings.simplefilter("ignore")
    a, b = (int(v) for v in args.seeds.split("-"))
    print(f"commit {provenance_commit()}; tumbling late noise {args.noise:g}; config {args.config}; "
          f"load {os.getloadavg()[0]:.1f}\n")
    print("| shot / method | start sample | RMSE mm | coverage | valid | start NEES12 | start NEES pos / vel / "
          "mom / rate | start position error mm | start position std mm | coverage first 60 / fast +-60 / rest | "
          "median NEES after start pos / vel / mom / rate |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    details = []
    for fault in args.faults.split(","):
        for seed in range(a, b + 1):
            shot = make_shot("tumbling", "late", fault, args.noise, seed)
            cfg = json.loads(args.config)
            cfg.setdefault("seed", {})["workers"] = 1
            with Capture() as cap:
                for m in args.methods.split(","):
                    tr = run_method(shot, m, json.loads(json.dumps(cfg)))
                    k = tr.info.get("init_sample")
                    k = int(k) if k is not None else int(np.flatnonzero(tr.valid)[0])
                    lab = f"{fault} s{seed} {m}"
                    if m in ("fixedlag", "rts") and cap.value is not None and not any(
                            d[0].startswith(f"{fault} s{seed} filter") for d in details):
                        run = cap.value[0]
                        ff = figures(shot, run.x, run.p, run.processed, run.k0)
                        print(row(f"{fault} s{seed} filter", ff), flush=True)
                        details.append((f"{fault} s{seed} filter", ff))
                    f = figures(shot, tr.state, tr.covariance, tr.valid, k)
                    print(row(lab, f), flush=True)
                    details.append((lab, f))
    if args.samples:
        for lab, f in details:
            if not (lab.endswith("filter") or lab.endswith("ukf")):
                continue
            print(f"\n{lab}: start {f['k']}, fastest rotation {f['kf']}, array {f['region'][0]}-{f['region'][1]}")
            print("| sample | NEES pos | vel | mom | rate |")
            print("|---|---|---|---|---|")
            for j in f["idx"][f["idx"] >= f["k"]][::8]:
                print(f"| {j} | " + " | ".join(f"{f['nb'][b][j]:.1f}" for b in BLOCKS) + " |")


if __name__ == "__main__":
    main()
