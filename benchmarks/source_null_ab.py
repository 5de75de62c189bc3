"""In-process A/B of the graph's source-test bootstrap null (``graph.score_null``): the draws as at
commit 5d63777 (robust / model-error weights refreshed at every Levenberg-Marquardt step) against the
current code's (taken once from the draw's residuals at the dipole's solution, held through its solve),
at the same point of the same run: both choices, null thresholds, and CPU.  Each run stops after the
test (the track depends on the null through its choice alone).

    DRAWS=N python benchmarks/source_null_ab.py SPEC [SPEC ...]

SPEC: ``hard:SCENARIO:START:FAULTS:NOISE:SEED`` (the hard_records shot; the whole-record first pass's
graph) or ``SCENARIO:NOISE:SEED:RATE:finite|point`` (``-`` for the scenario's own seed or rate; the
graph at ``source = auto`` on the shot without its size, as ``finite_magnet.py``) or ``pm:NOISE:START:SEED``
(a point-dipole process-model shot, ``ukf_updates.make_shot``; the graph at its defaults, as
``source_null_tail.py pool``; the null runs only where the score passes the screen).  DRAWS: the null's
draws (default ``common.SOURCE_NULL_DRAWS``).  Run from the repository root (it reads the old
function with ``git show``).
"""
import copy
import dataclasses
import os
import subprocess
import sys
import time
import warnings

sys.path.insert(0, __file__.rsplit("/", 1)[0])
import numpy as np

from magfilter.config import as_config
from magfilter.estimators import common, graph, offsets, run_method
from magfilter.scenario import load_scenario, simulate

old_src = subprocess.run(["git", "show", "5d63777:magfilter/estimators/graph.py"], capture_output=True, text=True).stdout
i = old_src.index("def score_null(")
j = old_src.index("\ndef _null_test(")
ns = vars(graph).copy()
exec(old_src[i:j].replace("def score_null(", "def old_score_null("), ns)
old_score_null = ns["old_score_null"]
new_score_null = graph.score_null
stash = {}
def both(*a, **k):
    c0 = time.process_time()
    new = new_score_null(*a, **k)
    c1 = time.process_time()
    old = old_score_null(*a, **k)
    c2 = time.process_time()
    stash.update(new=new, old=old, cpu_new=c1 - c0, cpu_old=c2 - c1)
    return new
graph.score_null = both
class Abort(Exception):
    pass
orig_nt = graph._null_test
def nt(test, dof, draws):
    stash.clear()
    t0 = copy.deepcopy(test)
    keep_new, tn = orig_nt(copy.deepcopy(test), dof, draws)
    if not stash:
        print(f"RESULT {tag}: score {test['auto_source_score']:.4g}, below the screen: null not run", flush=True)
        raise Abort
    keep_old, to = orig_nt(t0, dof, lambda: stash["old"])
    def f(t):
        return (f"thr {t['auto_source_null_threshold']:.6g} mean {t['auto_source_null_mean']:.6g} "
                f"p {t['auto_source_null_p']:.4g} c3z {t['auto_source_null_c3_z']:.6g} draws {t['auto_source_null_draws']}")
    d = np.nanmax(np.abs(stash["new"] - stash["old"]), axis=0)
    print(f"RESULT {tag}: score {test['auto_source_score']:.6g}\n  old (refreshed) keep={keep_old} {f(to)} cpu {stash['cpu_old']:.1f} s"
          f"\n  new (held)      keep={keep_new} {f(tn)} cpu {stash['cpu_new']:.1f} s\n  max |draw diff| score {d[0]:.3g} c3z {d[1]:.3g}"
          f"  same decision: {keep_old == keep_new}", flush=True)
    raise Abort
graph._null_test = nt
if os.environ.get("DRAWS"):
    common.SOURCE_NULL_DRAWS = int(os.environ["DRAWS"])
warnings.simplefilter("ignore")
for spec in sys.argv[1:]:
    tag = spec
    if spec.startswith("hard:"):
        from hard_records import make_shot
        _, scen, start, fault, noise, seed = spec.split(":")
        shot = make_shot(scen, start, fault, float(noise), int(seed))
        try:
            offsets.shot_channels(shot, as_config({}))
            print(f"RESULT {tag}: the first pass ran no source test", flush=True)
        except Abort:
            pass
        continue
    if spec.startswith("pm:"):
        from ukf_updates import make_shot as pm_shot
        _, noise, start, seed = spec.split(":")
        try:
            run_method(pm_shot(float(start), float(noise), int(seed)), "graph", {"seed": {"workers": 1}})
            print(f"RESULT {tag}: no source test reached", flush=True)
        except Abort:
            pass
        continue
    name, noise, seed, rate, kind = spec.split(":")
    sc = load_scenario(name)
    if rate != "-":
        sc = dataclasses.replace(sc, sample_rate=float(rate))
    s = sc if kind == "finite" else dataclasses.replace(sc, magnet=None, magnet_uniform=False)
    shot = simulate(s, noise=float(noise), seed=None if seed == "-" else int(seed))
    unsized = dataclasses.replace(shot, attrs={k: v for k, v in shot.attrs.items() if "magnet" not in k})
    try:
        run_method(unsized, "graph", {"model": {"source": "auto"}})
        print(f"RESULT {tag}: no source test reached", flush=True)
    except Abort:
        pass
