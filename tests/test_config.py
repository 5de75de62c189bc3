"""The typed configuration: one frozen dataclass per TOML table, built by
``load_config`` with the strict checks, and no string lookups of the
configuration outside ``magfilter/config.py``."""

from __future__ import annotations

import ast
import dataclasses
from pathlib import Path

import pytest

import magfilter
from magfilter.config import RANGES, TABLES, Config, as_config, load_config
from magfilter.data import MagfilterError

ROOT = Path(magfilter.__file__).parent
SECTION_NAMES = {"cfg", "config", "sc", "gc", "u", "sub"}
"""Names the package gives configuration objects and their sections."""


def string_lookups(source: str) -> list[tuple[int, str]]:
    """Lines that look configuration up by string: a subscript or ``.get``
    with a table name (``cfg["ukf"]``), a string subscript or ``.get`` of a
    field on a configuration name (``sc["snr"]``), or ``DEFAULTS``."""
    tables = set(TABLES)
    fields = {f.name for cls in TABLES.values() for f in dataclasses.fields(cls)}
    out = []
    for node in ast.walk(ast.parse(source)):
        key = base = None
        if isinstance(node, ast.Subscript) and isinstance(node.slice, ast.Constant):
            key, base = node.slice.value, node.value
        elif (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == "get"
              and node.args and isinstance(node.args[0], ast.Constant)):
            key, base = node.args[0].value, node.func.value
        if isinstance(node, ast.Name) and node.id == "DEFAULTS":
            out.append((node.lineno, "DEFAULTS"))
        if not isinstance(key, str):
            continue
        name = base.attr if isinstance(base, ast.Attribute) else base.id if isinstance(base, ast.Name) else None
        if key in tables and (name is None or name in SECTION_NAMES):        # cfg["ukf"], load_config()["ukf"]
            out.append((node.lineno, f"{name or '(...)'}[{key!r}]"))
        elif key in fields and name in SECTION_NAMES:
            out.append((node.lineno, f"{name}[{key!r}]"))
    return out


def test_the_lookup_finder_finds_lookups():
    code = ('a = cfg["ukf"]["gate"]\nb = sc["snr"]\nc = self.cfg["seed"]\nd = u.get("gate", 6)\n'
            'e = DEFAULTS["seed"]\nf = cfg.ukf.gate\ng = info["gate"]\nh = (cfg or load_config())["seed"]\n'
            'i = shot_toml["seed"]\n')
    assert sorted({ln for ln, _ in string_lookups(code)}) == [1, 2, 3, 4, 5, 8]


def test_no_string_lookups_of_the_configuration_outside_config_py():
    bad = [f"{p.relative_to(ROOT)}:{ln}: {what}" for p in sorted(ROOT.rglob("*.py")) if p.name != "config.py"
           or p.parent != ROOT for ln, what in string_lookups(p.read_text(encoding="utf-8"))]
    assert not bad, "configuration looked up by string (use the typed sections): " + "; ".join(bad)


def test_one_frozen_documented_dataclass_per_table():
    cfg = load_config()
    assert set(TABLES) == {"model", "seed", "ukf", "graph", "health"}
    for table, cls in TABLES.items():
        section = getattr(cfg, table)
        assert isinstance(section, cls) and dataclasses.is_dataclass(section)
        for f in dataclasses.fields(cls):
            assert f.metadata.get("doc") and "unit" in f.metadata, f"{table}.{f.name} is not documented"
            assert f.default is not dataclasses.MISSING, f"{table}.{f.name} has no default"
        with pytest.raises(dataclasses.FrozenInstanceError):
            setattr(section, dataclasses.fields(cls)[0].name, 0)
    for dotted in RANGES:             # every range rule names a field
        table, key = dotted.split(".")
        assert key in {f.name for f in dataclasses.fields(TABLES[table])}, dotted


def test_files_and_overrides_are_typed(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text('[model]\nq_accel = 1000\nshape = [0.0, 0.001]\n[seed]\nworkers = 1.0\n[graph]\ncalibrate = true\n')
    cfg = load_config(f, overrides={"ukf": {"gate": 4}})
    assert cfg.model.q_accel == 1000.0 and isinstance(cfg.model.q_accel, float)
    assert cfg.model.shape == (0.0, 0.001)
    assert cfg.seed.workers == 1 and isinstance(cfg.seed.workers, int)
    assert cfg.graph.calibrate is True and cfg.ukf.gate == 4.0
    assert cfg.model.q_dipole == load_config().model.q_dipole        # omitted keys keep the defaults
    assert as_config({"ukf": {"gate": 4}}) == load_config(overrides={"ukf": {"gate": 4}})
    assert as_config(cfg) is cfg and as_config(None) == Config()
    derived = cfg.replace(health={"offsets": "pretrigger"}, graph={"calibrate": "offsets"})
    assert derived.health.offsets == "pretrigger" and derived.graph.calibrate == "offsets"
    assert cfg.health.offsets == "auto" and derived.ukf == cfg.ukf
    assert load_config(overrides=cfg.to_dict()) == cfg


@pytest.mark.parametrize("text, message", [
    ("[model]\nq_acel = 1\n", "c.toml: model.q_acel: unknown key (allowed: "),
    ("[modle]\nq_accel = 1\n", "c.toml: modle: unknown key (allowed: graph, health, model, seed, ukf)"),
    ("[ukf]\ngate = \"wide\"\n", "c.toml: ukf.gate: must be float, got str"),
    ("[ukf]\ngate = 0.0\n", "c.toml: ukf.gate: is 0.0, allowed range (0, inf)"),
    ("[seed]\nworkers = 2.5\n", "c.toml: seed.workers: must be an integer, got 2.5"),
    ("[health]\npolarity_check = 1\n", "c.toml: health.polarity_check: must be bool, got int"),
    ("[graph]\ncalibrate = \"maybe\"\n", "c.toml: graph.calibrate: must be true, false"),
])
def test_bad_files_are_refused_in_one_line(tmp_path, text, message):
    f = tmp_path / "c.toml"
    f.write_text(text)
    with pytest.raises(MagfilterError) as e:
        load_config(f)
    assert message in str(e.value).replace(str(tmp_path) + "/", "") and "\n" not in str(e.value)


def test_bad_overrides_are_refused():
    with pytest.raises(MagfilterError, match=r"ukf\.gaet: unknown key"):
        load_config(overrides={"ukf": {"gaet": 1.0}})
    with pytest.raises(MagfilterError, match="modle: unknown key"):
        load_config(overrides={"modle": {}})


def test_batch_start_window_holds_its_line_guesses():
    """A start window shorter than two init windows would silently disable the batch start."""
    with pytest.raises(MagfilterError, match=r"seed\.start_window.*twice seed\.init_window"):
        load_config(overrides={"seed": {"start_window": 20, "init_window": 12}})
    assert load_config(overrides={"seed": {"start_window": 24, "init_window": 12}}).seed.start_window == 24
