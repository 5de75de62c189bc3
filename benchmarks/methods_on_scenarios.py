"""Every method on every built-in scenario (0.1 % noise): that it runs, what it
gives inside the array, and whether ../shared/tools/check_files.py accepts
its track file (where ../shared is present).

Usage: python benchmarks/methods_on_scenarios.py
"""

import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

from magfilter.estimators import METHODS, run_method
from magfilter.evaluate import track_errors
from magfilter.io import write_shot, write_track
from magfilter.scenario import load_scenario, simulate

warnings.simplefilter("ignore")
CHECKER = Path(__file__).resolve().parent.parent.parent / "shared" / "tools" / "check_files.py"
SCENARIOS = ("straight_yaw", "complex_manoeuvre", "sand_target", "tumbling")


def main() -> None:
    print("| scenario | method | valid in array | position RMSE (mm) | attitude RMSE (deg) | s | contract check |")
    print("|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as d:
        for name in SCENARIOS:
            shot = simulate(load_scenario(name))
            write_shot(shot, Path(d) / "s.h5")
            for m in METHODS:
                t0 = time.perf_counter()
                tr = run_method(shot, m)
                sec = time.perf_counter() - t0
                write_track(tr, Path(d) / "t.h5")
                check = "n/a (no ../shared)"
                if CHECKER.exists():
                    out = subprocess.run([sys.executable, str(CHECKER), str(Path(d) / "s.h5"), str(Path(d) / "t.h5")],
                                         capture_output=True, text=True)
                    check = out.stdout.strip().splitlines()[-1] if out.returncode == 0 else "FAIL: " + out.stdout.strip()
                e = track_errors(shot, tr)
                print(f"| {name} | {m} | {e['n_valid']}/{e['n_region']} | {e.get('pos_rmse_mm', float('nan')):.3f} | "
                      f"{e.get('att_rmse_deg', float('nan')):.3f} | {sec:.1f} | {check} |", flush=True)


if __name__ == "__main__":
    main()
