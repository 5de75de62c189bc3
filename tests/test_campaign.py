"""The Monte Carlo campaign: scores against truth and bound, the same rows
locally and on a Dask cluster, and the command line."""

import numpy as np
from conftest import run_cli

from magfilter.campaign import PROCESS_MODEL, Job, jobs_of, run_campaign, run_job, table


def _strip_time(rows):
    return [{k: v for k, v in r.items() if k != "us_per_sample"} for r in rows]


def test_job_scores_every_method_against_truth_and_bound():
    rows = run_job(Job(PROCESS_MODEL, None, 0.001, 1, ("ukf", "rts")))
    assert [r["method"] for r in rows] == ["ukf", "rts"]
    for r in rows:
        assert r["n_valid"] == r["n_region"] > 100
        assert 0.5 < r["rmse_over_bound"] < 2.5
        assert 0.0 <= r["pos_cov95"] <= 1.0 and 0.0 <= r["ang_cov95"] <= 1.0
        assert 3.0 < r["nees"] < 40.0
    assert rows[1]["pos_rmse_mm"] < rows[0]["pos_rmse_mm"]


def test_scenario_jobs_score_entry_and_exit():
    r = run_job(Job("sand_target", None, 0.001, 0, ("rts",)))[0]
    assert np.isfinite(r["entry_ang_err_deg"]) and np.isfinite(r["exit_ang_err_deg"])
    assert 0.0 <= r["entry_cov95"] <= 1.0


def test_pool_and_dask_cluster_give_the_local_rows():
    from distributed import LocalCluster

    jobs = jobs_of([PROCESS_MODEL], [None], [0.001], ["ukf"], 2)
    local = run_campaign(jobs, workers=1, progress=False)
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None) as cluster:
        remote = run_campaign(jobs, dask_address=cluster.scheduler_address, progress=False)
    pooled = run_campaign(jobs, workers=2, progress=False)      # the local process pool
    key = lambda r: (r["seed"], r["method"])  # noqa: E731
    assert _strip_time(sorted(local, key=key)) == _strip_time(sorted(remote, key=key))
    assert _strip_time(sorted(local, key=key)) == _strip_time(sorted(pooled, key=key))
    text = table(local)
    assert "| process_model | eight | 0.001 | ukf | 2/2 | 1.00 |" in text


def test_bench_command_writes_the_table(tmp_path):
    out = run_cli("bench", "--scenarios", "process_model", "--methods", "ukf", "--seeds", "1", "--workers", "1",
                  "--quiet", "--out", tmp_path / "c.md")
    assert out.returncode == 0, out.stderr
    assert "| process_model | eight | 0.001 | ukf | 1/1 |" in (tmp_path / "c.md").read_text()
    assert (tmp_path / "c.json").exists()
    bad = run_cli("bench", "--methods", "kalman", "--out", tmp_path / "d.md")
    assert bad.returncode == 2 and "kalman" in bad.stderr and not (tmp_path / "d.md").exists()
