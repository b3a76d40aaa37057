"""What each batch stage reads, writes and runs, by calling the library.

A stage is described by a :class:`StagePlan`: its input files (role ->
path), its output files, its parameters, and a function that makes the
outputs from the inputs. The plans of one session chain together: each
stage that yields a session file reads the session written by the nearest
stage before it. Outputs of session ``ID`` live in ``sessions/ID/``::

    ingest.h5  clean.h5  lift.h5  fit.h5   session files (docs/formats.md)
    predict.h5                             prediction file (labpipe predict)
    evaluate.json                          forecast error at chosen horizons

Every writer here is atomic (:func:`labpipe.session.write_session`,
:func:`~labpipe.prediction.write_prediction`,
:func:`~labpipe.session.atomic_write`), so an interrupted stage leaves its
previous output or none, never a partial file under the final name.
"""

from __future__ import annotations

import glob as globlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from labpipe.errors import InputError, LabpipeError

EVALUATION_FORMAT = "labpipe-batch-evaluation"


@dataclass(frozen=True)
class FileRef:
    """A file on this machine and the name the manifest shows for it (relative to the output root if inside it)."""

    path: Path
    shown: str


@dataclass
class StagePlan:
    """One stage of one session: inputs, outputs, parameters and how to run it."""

    stage: str
    inputs: dict[str, FileRef]
    outputs: dict[str, FileRef]
    params: dict[str, Any]
    run: Callable[[], None] = field(repr=False)


def ref(path: Path, root: Path) -> FileRef:
    """``path`` named relative to ``root`` when it lies inside it, absolute otherwise."""
    path = Path(path)
    try:
        return FileRef(path, path.relative_to(root).as_posix())
    except ValueError:
        return FileRef(path, str(path))


def limit_torch_threads(threads: int | None) -> None:
    """Keep torch to this worker's share of the cores (numpy's is set by the executor's environment)."""
    if threads:
        import torch

        if torch.get_num_threads() != threads:
            torch.set_num_threads(threads)


# --------------------------------------------------------------- sessions
def _ingest(src: Path, out: Path, reader: dict[str, Any]) -> None:
    from labpipe.io.registry import read
    from labpipe.session import write_session

    opts = {k: v for k, v in reader.items() if k != "format"}
    write_session(read(src, reader.get("format", "auto"), **opts), out)


def _clean(src: Path, out: Path, steps: list[dict[str, Any]]) -> None:
    from labpipe.clean import clean_session
    from labpipe.session import read_session, write_session

    write_session(clean_session(read_session(src), steps), out)


def _lift(src: Path, depth: Path, rig: Path, out: Path, p: dict[str, Any]) -> None:
    from labpipe.camera import load_cameras
    from labpipe.lift import lift_with_depth
    from labpipe.session import read_session, write_session

    cams = load_cameras(rig)

    def pick(name: str | None, what: str) -> Any:
        if name is None:
            if len(cams) != 1:
                raise LabpipeError(f"{rig}: holds cameras {', '.join(cams)}; set [batch.lift] {what}")
            return next(iter(cams.values()))
        if name not in cams:
            raise LabpipeError(f"{rig}: no camera {name!r} (it has {', '.join(cams)})")
        return cams[name]

    cam = pick(p["camera"], "camera")
    dcam = pick(p["depth_camera"], "depth_camera") if p["depth_camera"] else None
    lifted = lift_with_depth(read_session(src), depth, cam, depth_scale=p["depth_scale"], patch=p["patch"],
                             min_depth=p["min_depth"], max_depth=p["max_depth"], depth_camera=dcam,
                             frame=p["frame"], surface_offset=p["surface_offset"], dataset=p["dataset"])
    write_session(lifted, out)


def _fit(src: Path, out: Path, frames: str) -> None:
    from labpipe.fit import fit_session
    from labpipe.session import read_session, write_session

    write_session(fit_session(read_session(src), frames=frames), out)  # type: ignore[arg-type]


def _predict(src: FileRef, bundle_dir: FileRef, out: Path, p: dict[str, Any], threads: int | None) -> None:
    from labpipe.bundle import load_bundle
    from labpipe.predict import predict_session
    from labpipe.prediction import write_prediction
    from labpipe.session import read_session

    limit_torch_threads(threads)
    bundle = load_bundle(bundle_dir.path)
    pred = predict_session(bundle, read_session(src.path), float(p["horizon_ms"]), src.shown,
                           device=p["device"], batch=int(p["batch"]))
    # Names relative to the output root, so two output trees of the same batch hold the same bytes.
    write_prediction(pred, out, bundle_dir.shown, src.shown)


def evaluate_prediction(prediction: Path, session_file: Path, horizons_ms: list[float]) -> dict[str, Any]:
    """Mean joint position error of a prediction file against what the session recorded next.

    Parameters
    ----------
    prediction
        A file of :func:`labpipe.predict.write_prediction`: row ``n``
        forecasts the frames after frame ``frame_index[n]`` (model frame rate).
    session_file
        The session the prediction was made from; its keypoints, taken at
        the model's frame rate, are the truth.
    horizons_ms
        Where to report the error; a horizon beyond the prediction is left out.

    Returns
    -------
    dict
        ``horizons_ms``, ``error`` (session units, NaN where no row had a
        recorded future), ``rows`` per horizon, ``units`` and ``fps``.
    """
    import numpy as np

    from labpipe.prediction import PREDICTION_FORMAT
    from labpipe.session import open_hdf5, read_session

    with open_hdf5(prediction) as f:
        if f.attrs.get("format") != PREDICTION_FORMAT:
            raise InputError(prediction, f"not a labpipe prediction file (format {f.attrs.get('format')!r})")
        fps = float(f.attrs["fps"])
        frame_index = f["frame_index"][()]
        positions = f["positions"][()]
    session = read_session(session_file)
    step = max(1, int(round(session.fps / fps)))
    truth = session.keypoints[::step]
    out_ms, errors, rows = [], [], []
    for ms in horizons_ms:
        k = int(round(float(ms) * fps / 1000.0)) - 1
        if k < 0 or k >= positions.shape[1]:
            continue
        target = frame_index + k + 1
        ok = target < len(truth)
        diff = positions[ok, k] - truth[target[ok]]
        dist = np.sqrt((diff**2).sum(-1))
        finite = dist[np.isfinite(dist)]
        out_ms.append(float(ms))
        errors.append(float(finite.mean()) if finite.size else float("nan"))
        rows.append(int(ok.sum()))
    return {"format": EVALUATION_FORMAT, "metric": "mean joint position error", "units": session.units,
            "fps": fps, "horizons_ms": out_ms, "error": errors, "rows": rows}


def _evaluate(pred: Path, src: Path, out: Path, horizons_ms: list[float]) -> None:
    from labpipe.session import atomic_write

    result = evaluate_prediction(pred, src, horizons_ms)
    text = json.dumps(result, indent=1, sort_keys=True, allow_nan=True) + "\n"
    atomic_write(out, lambda tmp: tmp.write_text(text, encoding="utf-8"))


def session_plans(session: Any, stages: tuple[str, ...], params: dict[str, dict[str, Any]], root: Path,
                  bundle: FileRef | None, threads: int | None) -> list[StagePlan]:
    """The chained stage plans of one session (a :class:`~labpipe.batch.spec.SessionSpec`)."""
    folder = root / "sessions" / session.id
    plans: list[StagePlan] = []
    current: FileRef | None = None  # the latest session file
    predicted: FileRef | None = None
    for stage in stages:
        p = params[stage]
        out = ref(folder / f"{stage}.{'json' if stage == 'evaluate' else 'h5'}", root)
        if stage == "ingest":
            src = ref(session.files["input"], root)
            plans.append(StagePlan(stage, {"source": src}, {"session": out}, dict(session.reader),
                                   _bind(_ingest, src.path, out.path, dict(session.reader))))
        elif stage == "clean":
            plans.append(StagePlan(stage, {"session": current}, {"session": out}, p,
                                   _bind(_clean, current.path, out.path, p["steps"])))
        elif stage == "lift":
            if "depth" not in session.files or "rig" not in session.files:
                plans.append(StagePlan(stage, {"session": current}, {"session": out}, p,
                                       _bind(_missing, f"session {session.id}: the lift stage needs its depth and rig "
                                                       f"files (depth = ..., rig = ... on its source or row)")))
            else:
                depth, rig = ref(session.files["depth"], root), ref(session.files["rig"], root)
                plans.append(StagePlan(stage, {"session": current, "depth": depth, "rig": rig}, {"session": out}, p,
                                       _bind(_lift, current.path, depth.path, rig.path, out.path, p)))
        elif stage == "fit":
            plans.append(StagePlan(stage, {"session": current}, {"session": out}, p,
                                   _bind(_fit, current.path, out.path, p["frames"])))
        elif stage == "predict":
            assert bundle is not None
            inputs = {"session": current, **bundle_files(bundle, root)}
            plans.append(StagePlan(stage, inputs, {"prediction": out}, p,
                                   _bind(_predict, current, bundle, out.path, p, threads)))
            predicted = out
            continue
        elif stage == "evaluate":
            plans.append(StagePlan(stage, {"prediction": predicted, "session": current}, {"errors": out}, p,
                                   _bind(_evaluate, predicted.path, current.path, out.path, p["horizons_ms"])))
            continue
        current = out
    return plans


# labpipe.bundle's MANIFEST and WEIGHTS; not imported from there because that
# imports torch, which a rerun with nothing to do should not wait for
# (tests/test_batch.py checks that the names agree).
BUNDLE_FILES = ("model.json", "weights.pt")


def bundle_files(bundle: FileRef, root: Path) -> dict[str, FileRef]:
    """The files of a bundle a prediction depends on."""
    return {f"bundle/{name}": ref(bundle.path / name, root) for name in BUNDLE_FILES}


def _missing(message: str) -> None:
    raise LabpipeError(message)


def _bind(fn: Callable[..., None], *args: Any) -> Callable[[], None]:
    return lambda: fn(*args)


# ------------------------------------------------------------------ train
def training_files(experiment: Path) -> list[Path]:
    """The experiment file and the data files its protocol reads (what a retrain depends on).

    Read from the TOML directly rather than through
    :func:`labpipe.experiment.load_experiment`, which imports torch (the
    model registry): a rerun that has nothing to do should not pay for it.
    A bad experiment still fails the train stage, where it is loaded.
    """
    from labpipe.tomlfile import load_toml

    data = load_toml(experiment).get("data", {})
    data = data if isinstance(data, dict) else {}
    folder = experiment.parent

    def resolve(p: str) -> Path:
        return Path(p) if Path(p).is_absolute() else (folder / p).resolve()

    files = [experiment]
    if data.get("protocol") == "sessions":
        for key in ("train", "test"):
            specs = data.get(key, [])
            for spec in [specs] if isinstance(specs, str) else specs:
                files += sorted(Path(m) for m in globlib.glob(str(resolve(str(spec)))))
    elif "root" in data:
        root = resolve(str(data["root"]))
        sub = root / str(data["species"]) if data.get("protocol") == "liex" and "species" in data else root
        files += sorted(p for p in sub.rglob("*") if p.is_file())
    return files


def _train(experiment: Path, out_dir: Path, device: str, threads: int | None) -> None:
    from labpipe.experiment import load_experiment
    from labpipe.runner import run_experiment

    limit_torch_threads(threads)
    out_dir.mkdir(parents=True, exist_ok=True)
    run_experiment(load_experiment(experiment), out_dir, device=device)


def train_plan(model: Any, params: dict[str, Any], root: Path, threads: int | None) -> StagePlan:
    """The plan that trains a :class:`~labpipe.batch.spec.ModelSpec` given by an experiment, into ``models/NAME``."""
    out_dir = root / "models" / model.name
    inputs = {}
    for k, f in enumerate(training_files(model.experiment)):
        inputs["experiment" if k == 0 else f"data/{k}"] = ref(f, root)
    outputs = bundle_files(ref(out_dir, root), root)
    return StagePlan("train", inputs, outputs, dict(params),
                     _bind(_train, model.experiment, out_dir, params["device"], threads))
