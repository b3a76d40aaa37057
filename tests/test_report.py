"""The HTML report: self-contained (no external resource of any kind), its sections, the paper beside ours."""

from __future__ import annotations

import json
import re
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from labpipe.cli.main import main
from labpipe.clean import clean_session
from labpipe.demo import sample_path
from labpipe.errors import InputError
from labpipe.fit import fit_session
from labpipe.io import read
from labpipe.render import baseline_prediction
from labpipe.prediction import write_prediction
from labpipe.report import collect_inputs, paper_numbers, parse_markdown_tables, write_report
from labpipe.session import write_session

REPO = Path(__file__).resolve().parents[1]
URL_ATTRS = {"src", "href", "srcset", "data", "poster", "action", "formaction", "background", "xlink:href"}


class ResourceAudit(HTMLParser):
    """Every URL-bearing attribute, every <script>, <link>, <iframe> and <object>, and all CSS text."""

    def __init__(self) -> None:
        super().__init__()
        self.urls: list[tuple[str, str, str]] = []
        self.tags: list[str] = []
        self.css: list[str] = []
        self._in_style = False

    def handle_starttag(self, tag, attrs):
        self.tags.append(tag)
        for k, v in attrs:
            if k in URL_ATTRS and v is not None:
                self.urls.append((tag, k, v))
            if k == "style" and v:
                self.css.append(v)
        self._in_style = tag == "style"

    def handle_endtag(self, tag):
        self._in_style = False

    def handle_data(self, data):
        if self._in_style:
            self.css.append(data)


def assert_self_contained(text: str) -> ResourceAudit:
    audit = ResourceAudit()
    audit.feed(text)
    assert not {"script", "link", "iframe", "object", "embed", "base"} & set(audit.tags), audit.tags
    for tag, attr, url in audit.urls:
        assert url.startswith("data:") or url.startswith("#"), (tag, attr, url[:80])
    css = "\n".join(audit.css)
    assert "@import" not in css and "url(" not in css and "@font-face" not in css
    assert not re.search(r"(?i)\b(?:https?:)?//[a-z0-9.-]+\.[a-z]{2,}", re.sub(r"data:[^\"']+", "", text))
    return audit


@pytest.fixture(scope="module")
def demo_like(tmp_path_factory):
    """The shipped mouse, cleaned and fitted, a constant-velocity forecast file, and a fake bundle folder."""
    d = tmp_path_factory.mktemp("report")
    raw = read(sample_path("liex_mouse_S2.txt"), "liex", skeleton="liex-mouse")
    s = fit_session(clean_session(raw, [{"step": "jumps", "max_speed": 2000.0}, {"step": "median", "window": 3}]))
    write_session(s, d / "mouse.h5")
    pred = baseline_prediction(s, "constant_velocity", 25)
    write_prediction(pred, d / "mouse_cv.h5", "constant_velocity", str(d / "mouse.h5"))
    bundle = d / "mouse_hmr_canonical"
    bundle.mkdir()
    real = REPO / "runs" / "mouse_hmr_canonical" / "model.json"
    manifest = json.loads(real.read_text()) if real.is_file() else {
        "curve": [{"epoch": 0, "train": 0.5, "validation": 0.6}, {"epoch": 1, "train": 0.4, "validation": 0.59}],
        "metrics": {"test": {"mouse": {"reference": {"80": 0.38, "160": 0.48, "1000": 0.99}}}}}
    (bundle / "model.json").write_text(json.dumps(manifest))
    return d


def test_report_is_self_contained_and_has_every_section(demo_like: Path, tmp_path: Path):
    out = tmp_path / "r.html"
    inputs = collect_inputs([demo_like], benchmarks=REPO / "docs" / "benchmarks.md",
                            rig=REPO / "rigs" / "examples" / "mouse_region.toml", title="mouse <S2>")
    assert [p.name for p in inputs.sessions] == ["mouse.h5"]
    assert [p.name for p in inputs.predictions] == ["mouse_cv.h5"] and len(inputs.bundles) == 1
    write_report(inputs, out)
    text = out.read_text()
    audit = assert_self_contained(text)
    imgs = [u for t, a, u in audit.urls if t == "img"]
    assert len(imgs) >= 6 and all(u.startswith("data:image/png;base64,") for u in imgs)
    for heading in ("Data", "Cleaning", "Fit residuals", "Forecast errors of the models", "Forecasts of",
                    "Training", "Triggers"):
        assert f"<h2>{heading}" in text, heading
    assert "mouse &lt;S2&gt;" in text                       # titles are escaped
    assert "reject_jumps" in text and "median_filter" in text  # the cleaning steps and their counts
    assert "head_at_west_wall" in text                       # the rig's rules were scored
    # The paper's Table 2 mouse row sits beside the bundle's numbers.
    assert re.search(r'class="paper"><td>published \(docs/benchmarks.md\)</td><td>0.39</td><td>0.44</td>', text)


def test_paper_numbers_come_from_benchmarks_md():
    tables = parse_markdown_tables((REPO / "docs" / "benchmarks.md").read_text())
    assert paper_numbers(tables, "mouse", "reference")[80.0] == pytest.approx(0.39)
    assert paper_numbers(tables, "fish", "reference")[1000.0] == pytest.approx(0.11)
    assert paper_numbers(tables, "greeting", "euler")[80.0] == pytest.approx(0.52)
    assert paper_numbers(tables, "mouse", "mpjpe") is None


def test_cli_report_and_clean_errors(demo_like: Path, tmp_path: Path):
    out = tmp_path / "r.html"
    r = CliRunner().invoke(main, ["report", str(demo_like / "mouse.h5"), str(demo_like / "mouse_cv.h5"),
                                  "--joint", "body_0", "-o", str(out)], catch_exceptions=False)
    assert r.exit_code == 0, r.output
    assert "self-contained" in r.output and "Observed coordinates of body_0 (black)" in out.read_text()
    r = CliRunner().invoke(main, ["report", str(demo_like / "mouse.h5"), str(demo_like / "mouse_cv.h5"),
                                  "--joint", "nose", "-o", str(tmp_path / "bad.html")])
    assert r.exit_code == 1 and "has no joint 'nose'" in r.output and not (tmp_path / "bad.html").exists()
    r = CliRunner().invoke(main, ["report", str(tmp_path / "missing.h5"), "-o", str(tmp_path / "x.html")])
    assert r.exit_code == 1 and r.output.startswith("error: ") and "missing.h5: no such file" in r.output
    with pytest.raises(InputError, match="not a session, prediction"):
        collect_inputs([REPO / "README.md"])


def test_batch_folders_pass_over_foreign_hdf5(demo_like: Path, tmp_path: Path):
    import h5py
    import shutil

    batch = tmp_path / "batch"
    (batch / "sub").mkdir(parents=True)
    shutil.copy(demo_like / "mouse.h5", batch / "sub" / "mouse.h5")
    with h5py.File(batch / "tracker_output.h5", "w") as f:  # e.g. a DeepLabCut file left beside the results
        f["df_with_missing"] = np.zeros(3)
    found = collect_inputs([batch])
    assert [p.name for p in found.sessions] == ["mouse.h5"] and not found.predictions
    with pytest.raises(InputError, match="neither a labpipe session nor a prediction file"):
        collect_inputs([batch / "tracker_output.h5"])
