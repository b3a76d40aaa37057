"""`labpipe evaluate` with the zero-velocity model reproduces the paper's zero-velocity rows.

This pins the whole protocol as a user runs it (experiment file -> data ->
SRNN windows -> Euler metric -> table), not only the library functions.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from click.testing import CliRunner

from conftest import shared_file
from labpipe.cli.main import main

PAPER_ZERO_VELOCITY = {
    "greeting": [0.54, 0.89, 1.30, 1.49, 1.79, 1.74, 1.77, 1.80],
    "posing": [0.28, 0.57, 1.13, 1.37, 1.81, 2.14, 2.23, 2.78],
    "walkingdog": [0.60, 0.98, 1.36, 1.50, 1.74, 1.80, 1.87, 1.96],
    "walking": [0.39, 0.68, 0.99, 1.15],
}
FRAMES = [1, 3, 7, 9, 13, 15, 17, 24]


def h36m_experiment(tmp_path: Path, test_actions: list[str], rest: str) -> Path:
    """An experiment file on ../shared's Human3.6M (skips without it), trained on walking only: the training
    actions only feed the normalisation statistics here. ``rest`` is the TOML after ``[data]``."""
    root = shared_file("h36m/S5/greeting_1.txt.gz").parents[1]
    exp = tmp_path / "h36m.toml"
    exp.write_text(f"""
[experiment]
name = "h36m"
[data]
protocol = "h36m"
root = "{root}"
actions = ["walking"]
test_actions = {json.dumps(test_actions)}
{rest}""")
    return exp


def test_zero_velocity_rows_through_the_cli(tmp_path: Path):
    exp = h36m_experiment(tmp_path, ["greeting", "posing", "walkingdog", "walking"], """
[windows]
input = 50
test_output = 100
[model]
kind = "zero_velocity"
""")
    out = tmp_path / "zv.json"
    r = CliRunner().invoke(main, ["evaluate", str(exp), "--model", "zero_velocity", "--json", str(out)], catch_exceptions=False)
    assert r.exit_code == 0, r.output
    assert "| greeting | 0.54 | 0.89 | 1.30 |" in r.output
    results = json.loads(out.read_text())["results"]
    for action, row in PAPER_ZERO_VELOCITY.items():
        ours = np.round([results[action]["euler"][k] for k in FRAMES[: len(row)]], 2)
        np.testing.assert_array_equal(ours, row, err_msg=action)

