"""The package as installed: version, built-in data, logging and progress on the command line."""

from __future__ import annotations

import importlib.resources

from conftest import ROOT, run_cli

import magfilter
from magfilter.config import builtin_dir, resolve


def test_version_is_the_package_version():
    out = run_cli("--version")
    assert out.returncode == 0 and out.stdout.strip() == f"magfilter {magfilter.__version__}"


def test_builtin_scenarios_and_layouts_are_package_data():
    """Every TOML in the repository's scenarios/ is reachable as magfilter.builtin (what a wheel ships)."""
    data = importlib.resources.files("magfilter.builtin")
    in_repo = sorted(p.relative_to(ROOT / "scenarios").as_posix() for p in (ROOT / "scenarios").rglob("*.toml"))
    shipped = sorted([f.name for f in data.iterdir() if f.name.endswith(".toml")]
                     + [f"layouts/{f.name}" for f in (data / "layouts").iterdir() if f.name.endswith(".toml")])
    assert in_repo and shipped == in_repo
    assert resolve("eight", "layouts") == builtin_dir() / "layouts" / "eight.toml"
    assert resolve("sand_target", "scenarios").is_file()


def test_verbose_logs_and_no_progress_bar_into_a_pipe(tmp_path):
    shot = tmp_path / "s.h5"
    assert run_cli("simulate", "tumbling", "--out", shot).returncode == 0
    out = run_cli("-v", "track", shot, "--method", "polynomial", "--out", tmp_path / "t.h5")
    assert out.returncode == 0, out.stderr
    assert "debug: s.h5: polynomial took" in out.stderr
    assert "\r" not in out.stderr and "it/s" not in out.stderr and "sample/s" not in out.stderr
    quiet = run_cli("-q", "track", shot, "--method", "polynomial", "--out", tmp_path / "t2.h5")
    assert quiet.returncode == 0 and quiet.stderr == ""
