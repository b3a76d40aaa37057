"""Experiment files: parsing, validation with clear errors, overrides."""

from __future__ import annotations

from pathlib import Path

import pytest

from labpipe.errors import InputError
from labpipe.experiment import load_experiment

REPO = Path(__file__).resolve().parents[1]

GOOD = """
[experiment]
name = "t"
seed = 3
[data]
protocol = "liex"
species = "mouse"
root = "data"
[windows]
input = 20
output = 5
test_output = 7
[model]
kind = "zero_velocity"
[training]
lr = 1
max_epochs = 2
"""


def test_parse_and_resolve(tmp_path: Path):
    p = tmp_path / "e.toml"
    p.write_text(GOOD)
    e = load_experiment(p)
    assert e.name == "t" and e.seed == 3 and e.kind == "zero_velocity" and e.windows.input == 20
    assert e.training.lr == 1.0 and isinstance(e.training.lr, float)
    assert e.resolve(e.data["root"]) == (tmp_path / "data").resolve()
    e2 = load_experiment(p, {"training.max_epochs": 9, "windows.output": 3})
    assert e2.training.max_epochs == 9 and e2.windows.output == 3


@pytest.mark.parametrize(
    "edit, needle",
    [
        (('protocol = "liex"', 'protocol = "tea-leaves"'), "protocol must be one of"),
        (('kind = "zero_velocity"', 'kind = "oracle"'), "kind must be one of"),
        (("max_epochs = 2", 'max_epochs = "two"'), "max_epochs must be a int"),
        (("max_epochs = 2", "max_epoch = 2"), "unknown keys: max_epoch"),
        (("input = 20", "input = 1"), "input must be >= 2"),
        (("seed = 3", "seed = 1.5"), "seed must be an integer"),
        (("max_epochs = 2", "max_epochs = 2\nlr_decay = 1.5"), r"lr_decay must be in \(0, 1\]"),
    ],
)
def test_errors_name_the_problem(tmp_path: Path, edit, needle):
    p = tmp_path / "e.toml"
    p.write_text(GOOD.replace(*edit))
    with pytest.raises(InputError, match=needle) as info:
        load_experiment(p)
    assert str(p) in str(info.value)


def test_shipped_benchmark_experiments_parse():
    from labpipe.experiment import PROTOCOLS
    from labpipe.tomlfile import load_toml

    for p in sorted((REPO / "benchmarks" / "experiments").glob("*.toml")):
        if "batch" in load_toml(p):  # `labpipe batch` files live beside the experiments; they are not experiments
            continue
        e = load_experiment(p)
        assert e.protocol in PROTOCOLS
