"""Shared fixtures of the batch tests: synthetic sessions, a tiny bundle, batch files."""

from __future__ import annotations

import hashlib
from pathlib import Path

from labpipe.batch.synthetic import make_sessions
from labpipe.bundle import Bundle, save_bundle
from labpipe.skeleton import load_skeleton

LIEX = Path("/work/shared/data/liex")
if not LIEX.is_dir():  # the copy shipped inside labpipe (one mouse session, part of a fish)
    LIEX = Path(__file__).resolve().parents[1] / "labpipe" / "data"


def cv_bundle(folder: Path) -> Path:
    """A constant-velocity forecaster on the Lie-X mouse features: nothing to train, deterministic."""
    bundle = Bundle(kind="constant_velocity", model_config={"input_size": 12},
                    features={"kind": "liex_lie", "species": "mouse"},
                    skeleton_toml=load_skeleton("liex-mouse").to_toml(),
                    experiment={"windows": {"input": 20, "output": 10, "test_output": 25}}, fps=25.0)
    return save_bundle(bundle, folder)


def real_mouse() -> Path:
    """One real Lie-X mouse recording (the smallest)."""
    shared = LIEX / "mouse" / "S2.txt"
    return shared if shared.exists() else LIEX / "liex_mouse_S2.txt"


def write_batch(folder: Path, n_synthetic: int = 6, frames: int = 200, extra: str = "", stages: str | None = None,
                sources: str | None = None) -> Path:
    """A batch file over synthetic mouse sessions (and one real one), with a ready bundle."""
    make_sessions(folder / "data", n_synthetic, frames=frames, seed=7)
    real = folder / "real"
    real.mkdir(exist_ok=True)
    (real / "S2.txt").write_bytes(real_mouse().read_bytes())
    bundle = cv_bundle(folder / "bundle")
    stages = stages or '["ingest", "clean", "fit", "predict", "evaluate"]'
    sources = sources if sources is not None else f'''
[[batch.sources]]
name = "syn"
glob = "data/*.txt"
format = "liex"
skeleton = "liex-mouse"
metadata = {{ kind = "synthetic" }}

[[batch.sources]]
name = "mouse"
glob = "real/S*.txt"
format = "liex"
skeleton = "liex-mouse"
metadata = {{ kind = "real" }}
'''
    text = f'''[batch]
name = "test"
output = "out"
stages = {stages}
{extra}
{sources}
[batch.clean]
steps = [{{ step = "interpolate", max_gap = 5 }}, {{ step = "median", window = 3 }}]

[batch.models.cv]
bundle = "{bundle}"

[batch.predict]
horizon_ms = 400
'''
    path = folder / "batch.toml"
    path.write_text(text)
    return path


def tree_hashes(folder: Path) -> dict[str, str]:
    """sha256 of every output file under ``folder/sessions`` by relative path."""
    return {p.relative_to(folder).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted((folder / "sessions").rglob("*")) if p.is_file()}
