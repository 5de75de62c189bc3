"""The given size checked against the data (graph.\\_given_size_check): a
shot's magnet size that its voltages contradict is reported, and ``[model]
source = "auto"`` then tracks with the multipole of unknown shape."""

import dataclasses
import warnings

import numpy as np

from magfilter.estimators import run_method
from magfilter.scenario import load_scenario, simulate


def _sized(name: str, rate: float = 25e3, noise: float = 0.001):
    """The scenario's shot at ``rate``, with its body's overall length and
    diameter as the shot's magnet size (for the nosed body: the outline of its
    two coaxial cylinders, as a user would measure it; they are not one
    uniform cylinder)."""
    sc = dataclasses.replace(load_scenario(name), sample_rate=rate)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        shot = simulate(sc, noise=noise)
    span = np.r_[sc.magnet[:, 2] - sc.magnet[:, 0] / 2, sc.magnet[:, 2] + sc.magnet[:, 0] / 2]
    shot.attrs.update(magnet_length=float(span.max() - span.min()), magnet_diameter=float(sc.magnet[:, 1].max()))
    return shot


def test_a_given_size_the_data_contradict_is_reported_and_auto_falls_back():
    """afrl_nosed given its outline (100 x 50 mm) as a uniform cylinder: the
    check finds it contradicted and auto uses the multipole of unknown shape
    (the given cylinder was 3.5-6.7x its point-dipole twin at 0.1 %, its 95 %
    coverage 0.34-0.51: finite_magnet.md, session 10); the uniform
    afrl_projectile given its true size keeps the cylinder (at 20 and 12.5 kHz,
    for time).  The check's multipole has no lever (nested in the cylinder's
    model): its ratios are 49.6 and 3.4 against chi2_5 99.9 % = 20.5
    (review 11; with the lever, not nested, they were 56 and -13 against
    chi2_6's 22.5, at 25 kHz 70 and -4.5, the projectile's +0.74 without)."""
    tr = run_method(_sized("afrl_nosed", rate=20e3), "graph")
    assert "contradict" in tr.info["auto_source_check"], tr.info["auto_source_check"]
    assert tr.info["auto_source_check_lr"] > tr.info["auto_source_check_threshold"]
    assert tr.info["source_model"] == "multipole" and tr.info["auto_source_model"].startswith("multipole")
    assert "shape_c3_std" in tr.info and "lever_offset_m" in tr.info
    tr = run_method(_sized("afrl_projectile", rate=12.5e3), "graph")
    assert tr.info["source_model"] == "cylinder" and tr.info["auto_source_model"].startswith("cylinder")
    assert "fits" in tr.info["auto_source_check"], tr.info["auto_source_check"]
    assert tr.info["auto_source_check_lr"] <= tr.info["auto_source_check_threshold"]
    # nested: the check's multipole starts at the cylinder's solution (its prior costs 0.09), and its
    # solve only lowers the error (the non-nested check with the lever gave -12.9 here)
    assert tr.info["auto_source_check_lr"] > -1.0, tr.info["auto_source_check_lr"]
