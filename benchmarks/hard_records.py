"""Hard records: every method on shots that are not ideal.

Grid: scenario x start {far: the scenario's own start, 3.5 m before the
array, with its natural pre-trigger; late: 0.7 m before the first coil
plane, no pre-trigger} x faults {clean; offsets (per-coil DC offsets, std
0.2 % of the largest peak-to-peak); all (offsets + one dead coil + 20 spikes
of 5 % + a 20-sample NaN gap)} x noise x method x seed.  Figures over the
samples inside the array: position RMSE, 95 % position coverage and the
fraction of those samples that are valid.

    python benchmarks/hard_records.py [--scenarios a,b] [--noise 0,0.001,0.01]
        [--methods ukf,rts,graph,fixedlag,pointwise] [--seeds 3] [--workers 1]
        [--starts far,late] [--faults clean,offsets,all] [--config JSON] [--budget MIN]

Rows are appended to ``results/hard_records.jsonl`` as they finish (a
re-run skips rows already there); the table goes to ``results/hard_records.md``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time
import warnings
from multiprocessing import Pool
from pathlib import Path

import numpy as np
from provenance import commit as provenance_commit

RESULTS = Path(__file__).parent / "results"
STARTS = {"far": {}, "late": {"start_distance": 0.7, "pretrigger": 0}}
FAULTS = {"clean": {}, "offsets": {"offsets": 0.002},
          "all": {"offsets": 0.002, "dead": ("s2y",), "spikes": 20, "spike_height": 0.05, "nan_gap": 20}}


class _SharedFilter:
    """The forward filter run of one shot, shared by ``rts`` and ``fixedlag``.

    Both call :func:`magfilter.estimators.trajectory.filter_shot` with the same shot
    and configuration (channel analysis, first-pass offsets, seed, filter,
    recoveries) and only differ in the smoother run over it; neither
    modifies the run (they copy its ``info``), so the second method takes
    the first one's run instead of recomputing it.  ``ukf`` is the causal
    Tracker and does not use it.
    """

    def __init__(self) -> None:
        from magfilter.estimators import trajectory, ukf

        self.mod, self.orig, self.key, self.value, self.hits = ukf, trajectory.filter_shot, None, None, 0

    def __enter__(self) -> _SharedFilter:
        def shared(shot, cfg, progress=False, ch=None, ch_info=None, consider=False):
            # run_method decides the channels (and first-pass offsets) the same way for the same shot and config
            key = (id(shot), repr(cfg), consider)   # (consider: the start's sensitivity in the run)
            if key != self.key:
                self.key, self.value = key, self.orig(shot, cfg, progress, ch, ch_info, consider)
            else:
                self.hits += 1
            return self.value

        self.mod.filter_shot = shared
        return self

    def __exit__(self, *exc) -> None:
        self.mod.filter_shot = self.orig


class _SharedChannels:
    """The whole-record channel analysis with its first-pass offsets
    (:func:`magfilter.estimators.offsets.shot_channels`), shared by the
    methods of one shot.

    :func:`~magfilter.estimators.run_method` asks for it once per method
    (rts, graph and fixedlag, and ukf where it is not causal) with the same
    shot and configuration; on a record without a pre-trigger it runs the
    first pass (the factor graph with the offsets as variables), the larger
    part of each method's time on a late start.  Every method is handed a
    deep copy of the first call's result, so none can see another's changes.
    """

    def __init__(self) -> None:
        from magfilter.estimators import offsets

        self.mod, self.orig, self.key, self.value, self.hits = offsets, offsets.shot_channels, None, None, 0

    def __enter__(self) -> _SharedChannels:
        import copy

        def shared(shot, cfg):
            key = (id(shot), repr(cfg))
            if key != self.key:
                self.key, self.value = key, self.orig(shot, cfg)
            else:
                self.hits += 1
            return copy.deepcopy(self.value)

        self.mod.shot_channels = shared
        return self

    def __exit__(self, *exc) -> None:
        self.mod.shot_channels = self.orig


def make_shot(scen: str, start: str, fault: str, noise: float, seed: int):
    """The benchmark's shot: scenario, record start, faults, noise level and seed."""
    from magfilter.scenario import load_scenario, simulate

    sc = dataclasses.replace(load_scenario(scen), **STARTS[start], **FAULTS[fault])
    return simulate(sc, noise=noise, seed=sc.seed + 1000 * seed)


def cell_shots(cells: list[str]):
    """``(label, shot)`` for each ``scenario:fault:noise:seed[:start]`` cell (start ``late`` unless given),
    one shot at a time, the channel analysis and first pass shared by the runs made on it meanwhile; the
    label reads ``scenario start fault noise sSEED``."""
    for cell in cells:
        scen, fault, noise, seed, *rest = cell.split(":")
        start = rest[0] if rest else "late"
        shot = make_shot(scen, start, fault, float(noise), int(seed))
        with _SharedFilter(), _SharedChannels():
            yield f"{scen} {start} {fault} {noise} s{seed}", shot


def run_one(job: tuple) -> list[dict]:
    """Simulate one shot once and run every method of the job on it (the
    filter run shared by rts and fixedlag, the channel analysis and its
    first-pass offsets by every method that takes them)."""
    from magfilter.estimators import run_method
    from magfilter.evaluate import track_errors

    scen, start, fault, noise, seed, methods, overrides = job
    warnings.simplefilter("ignore")
    shot = make_shot(scen, start, fault, noise, seed)
    rows = []
    with _SharedFilter(), _SharedChannels():
        for m in methods:
            row = {"scenario": scen, "start": start, "faults": fault, "noise": noise, "seed": seed, "method": m,
                   "config": json.dumps(overrides, sort_keys=True)}
            t0 = time.perf_counter()
            try:
                cfg = json.loads(json.dumps(overrides))
                cfg.setdefault("seed", {})["workers"] = 1    # pool workers may not fork
                tr = run_method(shot, m, cfg)
                e = track_errors(shot, tr)
                row.update({"rmse_mm": e.get("pos_rmse_mm", np.nan), "coverage": e.get("pos_coverage95", np.nan),
                            "valid_frac": e["n_valid"] / max(e["n_region"], 1),
                            "events": ",".join(sorted(tr.events)),
                            "auto": "; ".join(f"{k}={v}" for k, v in tr.info.items() if k.startswith("auto_")
                                              and np.ndim(v) == 0)})
            except Exception as ex:
                row.update({"error": f"{type(ex).__name__}: {ex}"})
            row["seconds"] = time.perf_counter() - t0
            rows.append(row)
    return rows


def _key(r: dict) -> tuple:
    return (r["scenario"], r["start"], r["faults"], r["noise"], r["seed"], r["method"], r.get("config", "{}"))


def table(rows: list[dict], config: str = "{}") -> str:
    """Markdown table of the rows run with one configuration: medians over seeds."""
    groups: dict = {}
    for r in rows:
        if r.get("config", "{}") == config:
            groups.setdefault((r["scenario"], r["start"], r["faults"], r["noise"], r["method"]), []).append(r)
    lines = ["| scenario | start | faults | noise | method | seeds | RMSE mm (median) | 95 % coverage | "
             "valid in array | errors | s/shot | commits |", "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for key in sorted(groups, key=lambda k: (k[0], k[1], list(FAULTS).index(k[2]), k[3], k[4])):
        g = groups[key]
        ok = [r for r in g if "error" not in r]
        f = lambda name: np.nanmedian([r[name] for r in ok]) if ok else np.nan  # noqa: E731
        lines.append(f"| {key[0]} | {key[1]} | {key[2]} | {key[3]:g} | {key[4]} | {len(g)} | {f('rmse_mm'):.3g} | "
                     f"{f('coverage'):.2f} | {f('valid_frac'):.2f} | {len(g) - len(ok)} | "
                     f"{np.median([r['seconds'] for r in g]):.1f} | {','.join(sorted({str(r.get('commit', '?')) for r in g}))} |")
    return "\n".join(lines)


def compare(rows: list[dict], config: str) -> str:
    """Markdown table: the current rows run with ``config`` beside the same
    shots (scenario, start, faults, noise, seed) and method with the
    defaults, as they stood when the ``config`` row was run (the latest
    default row before it in ``rows``, all rows in run order, superseded
    included; else the first after it), so that both are of the same code."""
    base: dict = {}
    latest: dict = {}
    for r in rows:
        if r.get("config", "{}") == "{}":
            latest[_key(r)[:6]] = r
        elif r.get("config") == config and not r.get("superseded") and _key(r)[:6] in latest:
            base[id(r)] = latest[_key(r)[:6]]
    first = {}
    for r in rows:
        if r.get("config", "{}") == "{}":
            first.setdefault(_key(r)[:6], r)
    lines = ["| scenario | start | faults | noise | seed | method | RMSE mm default | RMSE mm this | "
             "coverage default | coverage this |", "|---|---|---|---|---|---|---|---|---|---|"]
    fmt = lambda r, k: ("error" if "error" in r else f"{r[k]:.3g}" if k == "rmse_mm" else f"{r[k]:.2f}")  # noqa: E731
    for r in sorted((r for r in rows if r.get("config", "{}") == config and not r.get("superseded")),
                    key=lambda r: _key(r)):
        b = base.get(id(r), first.get(_key(r)[:6]))
        if b is None:
            continue
        lines.append(f"| {r['scenario']} | {r['start']} | {r['faults']} | {r['noise']:g} | {r['seed']} | "
                     f"{r['method']} | {fmt(b, 'rmse_mm')} | {fmt(r, 'rmse_mm')} | {fmt(b, 'coverage')} | "
                     f"{fmt(r, 'coverage')} |")
    return "\n".join(lines)


def before_after(rows: list[dict]) -> str:
    """Markdown table: the rows re-run on a later commit (``--rerun``) beside
    the earlier rows of the same shot and method (medians over the seeds
    each has)."""
    old: dict = {}
    new: dict = {}
    for r in rows:
        if r.get("config", "{}") != "{}":
            continue
        k = (r["scenario"], r["start"], r["faults"], r["noise"], r["method"])
        (old if r.get("superseded") else new).setdefault(k, []).append(r)
    lines = ["| scenario | start | faults | noise | method | before: commits, seeds, RMSE mm, coverage | "
             "after: commit, seeds, RMSE mm, coverage |", "|---|---|---|---|---|---|---|"]

    def cell(g: list[dict]) -> str:
        ok = [r for r in g if "error" not in r]
        com = ",".join(sorted({str(r.get("commit", "?")) for r in g}))
        if not ok:
            return f"{com}, {len(g)}, failed ({g[0]['error'][:40]})"
        return (f"{com}, {len(g)}, {np.nanmedian([r['rmse_mm'] for r in ok]):.3g}, "
                f"{np.nanmedian([r['coverage'] for r in ok]):.2f}" + (f" ({len(g) - len(ok)} failed)" if len(ok) < len(g) else ""))

    for k in sorted(set(old) & set(new), key=lambda k: (k[0], k[1], list(FAULTS).index(k[2]), k[3], k[4])):
        lines.append(f"| {k[0]} | {k[1]} | {k[2]} | {k[3]:g} | {k[4]} | {cell(old[k])} | {cell(new[k])} |")
    return "\n".join(lines)


IGNORED_AUTO = ("auto_noise_median_V", "auto_attrs", "auto_source_shape", "auto_source_score",
                "auto_source_threshold", "auto_offsets_std_median")
"""``auto`` entries :func:`flagged` does not compare (figures that move with every draw, not decisions)."""


def _decisions(auto: str) -> dict:
    """A row's ``auto`` string as {entry: its head} (a number to two figures,
    a text up to its first '(' or ':'), for :func:`flagged`."""
    import re

    out = {}
    for part in re.split(r"; (?=auto_)", auto or ""):
        name, _, value = part.partition("=")
        if not name or name.startswith(IGNORED_AUTO):
            continue
        try:
            out[name[5:]] = f"{float(value):.2g}"
        except ValueError:
            out[name[5:]] = re.split(r"[(:]", value)[0].strip()[:48]
    return out


def flagged(rows: list[dict], commit: str) -> str:
    """Markdown table: the rows re-run on ``commit`` (``--rerun``) that are worse than the
    latest earlier row of the same shot and method, or lost: RMSE more than
    5 % above it; 95 % coverage outside 0.90-0.98 and further from that band
    than before; RMSE above 3x the median of the cell's current rows (its
    seeds) or coverage below 0.5; an error.  With the ``auto`` decisions
    whose heads differ (:func:`_decisions`)."""
    before: dict = {}
    cells: dict = {}
    current = [r for r in rows if r.get("config", "{}") == "{}" and not r.get("superseded")]
    for r in rows:
        if r.get("config", "{}") == "{}" and r.get("superseded"):
            before[_key(r)] = r
    for r in current:
        if "error" not in r:
            cells.setdefault(_key(r)[:4] + (r["method"],), []).append(r["rmse_mm"])
    off = lambda c: max(0.90 - c, c - 0.98, 0.0)  # noqa: E731
    lines = ["| scenario | start | faults | noise | method | seed | before: commit, RMSE mm, coverage | "
             "now: commit, RMSE mm, coverage | flags | auto decisions that differ (before -> now) |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in sorted((r for r in current if _key(r) in before and r.get("commit") == commit), key=_key):
        b = before[_key(r)]
        flags = []
        if "error" in r:
            flags.append("error")
        else:
            if r["rmse_mm"] > 3 * np.median(cells[_key(r)[:4] + (r["method"],)]) or r["coverage"] < 0.5:
                flags.append("lost")
            if "error" not in b and r["rmse_mm"] > 1.05 * b["rmse_mm"]:
                flags.append(f"RMSE {100 * (r['rmse_mm'] / b['rmse_mm'] - 1):+.0f} %")
            if "error" not in b and off(r["coverage"]) > off(b["coverage"]) + 1e-9:
                flags.append("coverage")
        if not flags:
            continue
        db, dn = _decisions(b.get("auto", "")), _decisions(r.get("auto", ""))
        diff = "; ".join(f"{k}: {db.get(k, '-')} -> {dn.get(k, '-')}" for k in sorted(set(db) | set(dn))
                         if db.get(k, "-") != dn.get(k, "-"))
        fmt = lambda x: (f"{x.get('commit', '?')}, error" if "error" in x  # noqa: E731
                         else f"{x.get('commit', '?')}, {x['rmse_mm']:.3g}, {x['coverage']:.2f}")
        lines.append(f"| {r['scenario']} | {r['start']} | {r['faults']} | {r['noise']:g} | {r['method']} | "
                     f"{r['seed']} | {fmt(b)} | {fmt(r)} | {', '.join(flags)} | {diff} |")
    return "\n".join(lines)


GOAL_METHODS = ("ukf", "rts", "graph", "fixedlag")
"""The methods issue 11's goals name."""


def goals(rows: list[dict], seeds: int = 3) -> str:
    """Markdown table: issue 11's goals on the current default rows of seeds
    ``0 .. seeds - 1``, per cell and method of :data:`GOAL_METHODS`: each
    seed's RMSE over the same seed's far clean row (same scenario, noise and
    method; median and largest; goal for rts and graph at 0.1 and 1 %: at
    most 1.5), the 95 % position coverage (median, range; goal 0.90-0.98 for
    all four, judged on the median: one seed's coverage is of a few hundred
    correlated samples), the smallest valid fraction inside the array (goal for ukf
    and fixedlag: 0.95) and the events (goal: entry and exit where the
    scenario has planes, i.e. sand_target here), with the commits the rows
    were run on and the goals missed."""
    current = [r for r in rows if r.get("config", "{}") == "{}" and not r.get("superseded") and r["seed"] < seeds
               and r["method"] in GOAL_METHODS]
    by = {_key(r)[:6]: r for r in current}
    cells: dict = {}
    for r in current:
        cells.setdefault((r["scenario"], r["start"], r["faults"], r["noise"], r["method"]), []).append(r)
    lines = ["| scenario | start | faults | noise | method | seeds | commits | RMSE / far clean (median, max) | "
             "95 % coverage (median; range) | valid in array (min) | events | goals missed |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for k in sorted(cells, key=lambda k: (k[0], k[1], list(FAULTS).index(k[2]), k[3], GOAL_METHODS.index(k[4]))):
        g = cells[k]
        ok = [r for r in g if "error" not in r]
        miss = [f"{len(g) - len(ok)} error(s)"] if len(ok) < len(g) else []
        ratio = []
        for r in ok:
            ref = by.get((k[0], "far", "clean", k[3], r["seed"], k[4]))
            if k[3] > 0 and ref is not None and "error" not in ref and ref["rmse_mm"] > 0:
                ratio.append(r["rmse_mm"] / ref["rmse_mm"])
        if k[4] in ("rts", "graph") and ratio and max(ratio) > 1.5:
            miss.append("1.5x")
        cov = [r["coverage"] for r in ok if np.isfinite(r["coverage"])]
        low, high = bool(cov) and np.median(cov) < 0.90, bool(cov) and np.median(cov) > 0.98
        if low or high:
            miss.append("coverage " + "/".join(w for w, f in (("low", low), ("high", high)) if f))
        val = [r["valid_frac"] for r in ok]
        if k[4] in ("ukf", "fixedlag") and val and min(val) < 0.95:
            miss.append("valid")
        ev = sorted({r.get("events", "") or "-" for r in ok})
        if k[0] == "sand_target" and any(r.get("events", "") != "entry,exit" for r in ok):
            miss.append("events")
        lines.append(f"| {k[0]} | {k[1]} | {k[2]} | {k[3]:g} | {k[4]} | {len(g)} | "
                     f"{','.join(sorted({str(r.get('commit', '?')) for r in g}))} | "
                     + (f"{np.median(ratio):.2f}, {max(ratio):.2f}" if ratio else "-") + " | "
                     + (f"{np.median(cov):.2f}; {min(cov):.2f}-{max(cov):.2f}" if cov else "-") + " | "
                     + (f"{min(val):.2f}" if val else "-") + f" | {','.join(ev)} | {', '.join(miss) or 'met'} |")
    return "\n".join(lines)


def mark_superseded(rows: list[dict]) -> bool:
    """Mark a row superseded (a 'before' row) exactly when a later row of the
    same shot, method and configuration exists; return whether any flag
    changed.  Rows are in the order they were run."""
    last = {_key(r): i for i, r in enumerate(rows)}
    changed = False
    for i, r in enumerate(rows):
        if (last[_key(r)] != i) != bool(r.get("superseded")):
            changed = True
            if last[_key(r)] != i:
                r["superseded"] = True
            else:
                r.pop("superseded")
    return changed


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenarios", default="straight_yaw,complex_manoeuvre,sand_target,tumbling")
    ap.add_argument("--noise", default="0,0.001,0.01")
    ap.add_argument("--methods", default="ukf,rts,graph,fixedlag,pointwise,twosample,polynomial")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--starts", default=",".join(STARTS))
    ap.add_argument("--faults", default=",".join(FAULTS))
    ap.add_argument("--config", default="{}", help="JSON overrides of the estimators' configuration, "
                                                   "e.g. '{\"model\": {\"model_error\": 0.001}}'")
    ap.add_argument("--budget", type=float, default=np.inf, help="minutes: launch no shot after this")
    ap.add_argument("--rerun", default="", help="methods whose rows from other commits are kept as 'before' "
                                                "rows and run again on this one")
    ap.add_argument("--commit", default="", help="the commit to record (run from an exported tree)")
    ap.add_argument("--table-only", action="store_true")
    a = ap.parse_args()
    RESULTS.mkdir(exist_ok=True)
    store = RESULTS / "hard_records.jsonl"
    done = [json.loads(ln) for ln in store.read_text().splitlines()] if store.exists() else []
    commit = a.commit or provenance_commit()
    again = set(filter(None, a.rerun.split(",")))
    # rows of --rerun methods from other commits are run again; they become 'before' rows (superseded) only
    # once their new row exists (mark_superseded), so a run cut short by --budget loses no row from the table
    have = {_key(r) for r in done if not r.get("superseded") and not (r["method"] in again and r.get("commit") != commit)}
    methods = a.methods.split(",")
    config = json.dumps(json.loads(a.config), sort_keys=True)
    jobs = []
    # seed outermost: a budget that runs out leaves whole seeds of the grid, not whole scenarios missing
    for seed in range(a.seeds):
        for scen in a.scenarios.split(","):
            for start in a.starts.split(","):
                for fault in a.faults.split(","):
                    for noise in map(float, a.noise.split(",")):
                        todo = tuple(m for m in methods if (scen, start, fault, noise, seed, m, config) not in have)
                        if todo:
                            jobs.append((scen, start, fault, noise, seed, todo, json.loads(config)))
    t_end = time.monotonic() + 60.0 * a.budget
    if not a.table_only and jobs:
        with Pool(a.workers) as pool, store.open("a") as fh:
            pending = iter(jobs)
            running = []
            for job in pending:
                if time.monotonic() > t_end:
                    break
                running.append(pool.apply_async(run_one, (job,)))
                while len(running) >= a.workers:
                    running[0].wait()
                    for res in [x for x in running if x.ready()]:
                        running.remove(res)
                        for r in res.get():
                            r.update(commit=commit, load=os.getloadavg()[0])
                            fh.write(json.dumps(r, default=float) + "\n")
                            fh.flush()
                            done.append(r)
                            print(f"{r['scenario']} {r['start']} {r['faults']} {r['noise']:g} seed {r['seed']} "
                                  f"{r['method']}: {r.get('rmse_mm', r.get('error'))} mm, cov "
                                  f"{r.get('coverage')}, {r['seconds']:.1f} s", flush=True)
            for res in running:
                for r in res.get():
                    r.update(commit=commit, load=os.getloadavg()[0])
                    fh.write(json.dumps(r, default=float) + "\n")
                    done.append(r)
    if mark_superseded(done):
        store.write_text("".join(json.dumps(r, default=float) + "\n" for r in done))
    current = [r for r in done if not r.get("superseded")]
    configs = sorted({r.get("config", "{}") for r in current}, key=lambda c: (c != "{}", c))
    text = "\n\n".join((f"### Configuration {c} against the defaults\n\n" + compare(done, c)) if c != "{}"
                         else "### Default configuration (the latest row of each shot and method)\n\n"
                         + table(current, c) for c in configs)
    text += (f"\n\n### Issue 11's goals on the current rows, seeds 0-{a.seeds - 1} (`goals`; noise 0: no RMSE ratio)"
             "\n\n" + goals(done, a.seeds))
    if any(r.get("superseded") for r in done):
        text += "\n\n### Re-run rows: before (earlier commits) and after\n\n" + before_after(done)
        text += (f"\n\n### Rows re-run on {commit} worse than their before row, or lost (per seed; `flagged`)"
                 "\n\n" + flagged(done, commit))
    print(text)
    notes = RESULTS / "hard_records_notes.md"
    (RESULTS / "hard_records.md").write_text(
        "# Hard records\n\nWritten by `benchmarks/hard_records.py` (see its docstring for the grid's meaning). "
        "Figures over the samples inside the array; the RMSE and coverage are medians over seeds.\n\n"
        + (notes.read_text() + "\n" if notes.exists() else "") + text + "\n")


if __name__ == "__main__":
    main()
