"""Figures: made from real outputs (the shipped Lie-X mouse, benchmark tables), written as PNG and SVG."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from labpipe import figures as F
from labpipe.demo import sample_path
from labpipe.errors import LabpipeError
from labpipe.io import read
from labpipe.render import baseline_prediction, prediction_errors
from labpipe.render.predictions import summarise_errors
from labpipe.report import horizon_rows, parse_markdown_tables

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def mouse():
    return read(sample_path("liex_mouse_S2.txt"), "liex", skeleton="liex-mouse")


def test_no_pyplot_global_state(mouse, tmp_path: Path):
    before = "matplotlib.pyplot" in sys.modules
    fig = F.per_joint_error({"zero_velocity": np.arange(5.0)}, mouse.skeleton.joint_names, "mm")
    F.save_figure(fig, tmp_path / "x")
    assert fig.canvas.__class__.__name__ == "FigureCanvasAgg"
    assert ("matplotlib.pyplot" in sys.modules) == before  # the library never imported pyplot itself


def test_error_vs_horizon_from_the_benchmark_tables(tmp_path: Path):
    tables = parse_markdown_tables((REPO / "docs" / "benchmarks.md").read_text())
    animals = [t for t in tables if t.section == "hmr-animals" and "reference" in t.caption]
    assert animals, "docs/benchmarks.md has no hmr-animals reference tables"
    ours, paper = horizon_rows(animals[0])
    assert "zero_velocity" in ours and paper and 80.0 in ours["zero_velocity"]
    fig = F.error_vs_horizon(ours, "rad", animals[0].heading, paper)
    png, svg = F.save_figure(fig, tmp_path / "horizon")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
    text = svg.read_text()
    assert text.lstrip().startswith("<?xml") and "<svg" in text
    # One line per method plus the paper's: the legend names each.
    for name in ours:
        assert name.replace("_", "") in text.replace("_", "") or name in text
    # SVGs carry no date: the same figure gives the same bytes.
    F.save_figure(F.error_vs_horizon(ours, "rad", animals[0].heading, paper), tmp_path / "again")
    assert (tmp_path / "again.svg").read_text() == text


def test_per_joint_filmstrip_and_trajectory_from_real_forecasts(mouse, tmp_path: Path):
    methods = {k: baseline_prediction(mouse, k, 10) for k in ("zero_velocity", "constant_velocity")}
    sums = {k: summarise_errors(prediction_errors(mouse, p), p.horizon_s) for k, p in methods.items()}
    # Real numbers, not placeholders: the error grows with the horizon and constant velocity overshoots.
    zv = sums["zero_velocity"].by_horizon
    assert np.all(np.diff(zv) > 0) and sums["constant_velocity"].by_horizon[-1] > zv[-1]
    fig = F.per_joint_error({k: s.by_joint for k, s in sums.items()}, mouse.skeleton.joint_names, "mm")
    assert F.save_figure(fig, tmp_path / "joints")[0].stat().st_size > 5_000
    row = 500
    rows = {"ground truth": mouse.keypoints[row + 1 : row + 11, 0]}
    rows.update({k: p.positions[row - (k == "constant_velocity"), :, 0] for k, p in methods.items()})
    fig = F.filmstrip({k: v[::2] for k, v in rows.items()}, [80, 160, 240, 320, 400], mouse.skeleton.bones)
    assert F.save_figure(fig, tmp_path / "film")[0].stat().st_size > 5_000
    with pytest.raises(LabpipeError, match="3 poses for 5 columns"):
        F.filmstrip({"x": rows["ground truth"][:3]}, [1, 2, 3, 4, 5], mouse.skeleton.bones)
    zvp = methods["zero_velocity"]
    starts = [100, 400, 800]
    fc = zvp.positions[starts, :, 0, 4, :]
    fig = F.trajectory_cone(mouse.timestamps, mouse.keypoints[:, 0, 4], starts, zvp.horizon_s, fc, zv,
                            ["body_4 x", "body_4 y", "body_4 z"], "mm")
    assert F.save_figure(fig, tmp_path / "traj")[1].read_text().count("<svg") == 1


def test_training_curves_from_a_bundle_manifest(tmp_path: Path):
    curve = [{"epoch": k, "train": 1.0 / (k + 1), "validation": 1.2 / (k + 1) + 0.05 * k} for k in range(8)]
    fig = F.training_curves({"m": curve})
    assert F.save_figure(fig, tmp_path / "curve", formats=("png",))[0].exists()
    with pytest.raises(LabpipeError, match="no training curves"):
        F.training_curves({"m": []})
