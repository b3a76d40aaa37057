"""The command line: one-line errors with exit status 1 and no output, help texts, the demo."""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
import pytest
from click.testing import CliRunner

from labpipe.cli.main import main

COMMANDS = ["ingest", "fit", "info", "skeletons", "demo", "clean", "lift", "calibrate", "triangulate", "export", "train", "evaluate", "predict", "ensemble"]


def run(*args: str):
    return CliRunner().invoke(main, list(args), catch_exceptions=False)


def liex_file(path: Path, rows: int = 6, joints: int = 5) -> Path:
    rng = np.random.default_rng(0)
    data = np.cumsum(rng.normal(size=(rows, joints * 3)), axis=0) * 10
    path.write_text("".join(" ".join(f"{v:.3f}" for v in r) + " \n" for r in data))
    return path


def assert_clean_failure(result, *needles: str) -> None:
    assert result.exit_code == 1, result.output
    lines = [ln for ln in result.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), result.output
    for n in needles:
        assert n in lines[0], lines[0]


def test_help_everywhere_has_an_example():
    r = run("--help")
    assert r.exit_code == 0 and "Example" in r.output
    for c in COMMANDS:
        r = run(c, "--help")
        assert r.exit_code == 0 and "Example" in r.output and len(r.output.splitlines()) > 5, c


def test_ingest_fit_info_pipeline(tmp_path: Path):
    src = liex_file(tmp_path / "m.txt")
    out = tmp_path / "m.h5"
    r = run("ingest", str(src), "-o", str(out), "--fps", "30")
    assert r.exit_code == 0 and out.exists() and "6 frames" in r.output
    r = run("fit", str(out))
    assert r.exit_code == 0 and "residual" in r.output
    with h5py.File(out) as f:
        assert f["fit/lie_params"].shape == (6, 1, 5, 6)
    r = run("info", str(out))
    assert r.exit_code == 0
    for needle in ["6 at 30 fps", "liex-mouse", "fit:", "bones", "ingest", "- fit"]:
        assert needle in r.output


BAD_INPUTS = {
    "wrong_columns.txt": ("1 2 3 4 5 6 7 8 9 10 11 12 13 14 15\n1 2 3 4 5 6 7 8 9 10 11 12 13 14\n", ["line 2", "expected 15", "found 14"]),
    "not_a_number.txt": ("1 2 3 4 5 6 7 8 9 10 11 12 13 14 15\n1 2 3 4 5 6 7 8 9 10 11 12 13 14 1.2.3\n", ["line 2", "'1.2.3'", "not a number"]),
    "empty.txt": ("", ["empty"]),
}


@pytest.mark.parametrize("name", sorted(BAD_INPUTS))
def test_bad_text_inputs(tmp_path: Path, name: str):
    body, needles = BAD_INPUTS[name]
    src = tmp_path / name
    src.write_text(body)
    out = tmp_path / "out.h5"
    result = run("ingest", str(src), "-o", str(out), "--skeleton", "liex-mouse")
    assert_clean_failure(result, str(src), *needles)
    assert list(tmp_path.iterdir()) == [src]  # no output, no temporary left behind


def test_skeleton_joint_count_mismatch(tmp_path: Path):
    src = liex_file(tmp_path / "fish.txt", joints=21)
    out = tmp_path / "o.h5"
    assert_clean_failure(run("ingest", str(src), "-o", str(out), "--skeleton", "liex-mouse"), str(src), "line 1", "expected 15", "found 63")
    assert not out.exists()


def test_truncated_and_foreign_hdf5(tmp_path: Path):
    src = liex_file(tmp_path / "m.txt", rows=300)
    good = tmp_path / "good.h5"
    assert run("ingest", str(src), "-o", str(good)).exit_code == 0
    trunc = tmp_path / "trunc.h5"
    trunc.write_bytes(good.read_bytes()[:3000])
    foreign = tmp_path / "foreign.h5"
    with h5py.File(foreign, "w") as f:
        f["images"] = np.zeros((2, 2))
    for cmd in (["fit"], ["info"]):
        assert_clean_failure(run(*cmd, str(trunc)), str(trunc), "truncated or corrupt")
    assert_clean_failure(run("fit", str(foreign)), str(foreign), "not a labpipe session")
    assert_clean_failure(run("info", str(foreign)), str(foreign), "holding images (2, 2)")
    out = tmp_path / "x.h5"
    assert_clean_failure(run("ingest", str(foreign), "-o", str(out)), str(foreign), "in no layout labpipe reads poses from")
    assert_clean_failure(run("ingest", str(trunc), "-o", str(out)), str(trunc), "truncated or corrupt")
    assert not out.exists()
    before = trunc.read_bytes()
    run("fit", str(trunc))
    assert trunc.read_bytes() == before  # a failed fit leaves its input alone


@pytest.mark.parametrize(
    "toml, needle",
    [
        ('name="cyc"\n[[joints]]\nname="a"\nparent="b"\n[[joints]]\nname="b"\nparent="a"\n', "cycle"),
        ('name="orphan"\n[[joints]]\nname="a"\n[[joints]]\nname="b"\nparent="ghost"\n', "'ghost'"),
    ],
)
def test_invalid_skeleton_files(tmp_path: Path, toml: str, needle: str):
    sk = tmp_path / "bad.toml"
    sk.write_text(toml)
    src = liex_file(tmp_path / "m.txt", joints=2)
    out = tmp_path / "o.h5"
    assert_clean_failure(run("ingest", str(src), "-o", str(out), "--skeleton", str(sk)), str(sk), needle)
    assert not out.exists()
    r = run("skeletons", str(sk))
    assert r.exit_code == 1 and "INVALID" in r.output and needle in r.output


def test_refuses_to_overwrite_without_force(tmp_path: Path):
    src = liex_file(tmp_path / "m.txt")
    out = tmp_path / "m.h5"
    out.write_bytes(b"precious")
    assert_clean_failure(run("ingest", str(src), "-o", str(out)), "exists")
    assert out.read_bytes() == b"precious"
    assert run("ingest", str(src), "-o", str(out), "--force").exit_code == 0


def test_skeletons_lists_builtins_and_user_folder(tmp_path: Path):
    (tmp_path / "rat.toml").write_text('name="rat"\n[[joints]]\nname="snout"\n[[joints]]\nname="tail"\nparent="snout"\n')
    r = run("skeletons", "--path", str(tmp_path))
    assert r.exit_code == 0
    for name in ["rat", "liex-fish", "liex-mouse", "h36m-32", "dlc-topdown-mouse"]:
        assert name in r.output


def test_usage_error_is_exit_2(tmp_path: Path):
    assert CliRunner().invoke(main, ["ingest"]).exit_code == 2


def test_demo_runs_on_shipped_samples(tmp_path: Path):
    r = run("demo", "--out", str(tmp_path))
    assert r.exit_code == 0, r.output
    assert (tmp_path / "liex_mouse_S2.h5").exists() and (tmp_path / "liex_fish_S6_first600.h5").exists()
    assert "residual" in r.output and "1147" in r.output
    # It ends with a forecast, an overlay video and a self-contained report, and says where they are.
    video, report = tmp_path / "liex_mouse_S2_overlay.mp4", tmp_path / "report.html"
    assert f"video:    {video}" in r.output and f"report:   {report}" in r.output
    import cv2

    cap = cv2.VideoCapture(str(video))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 125 and int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)) == 640
    cap.release()
    assert "<h2>Forecasts of" in report.read_text() and "<script" not in report.read_text()
