"""HMR benchmarks: the protocol proof, forecasting errors against baselines, model speed.

Rewrites the ``hmr-*`` sections of ``docs/benchmarks.md``. From the repository root::

    python benchmarks/bench_hmr.py speed       # forward latency at batch 1, training throughput
    python benchmarks/bench_hmr.py protocol    # zero-velocity rows of Table 1 through the harness
    python benchmarks/bench_hmr.py animals     # fish and mouse: HMR vs zero-velocity, constant velocity, Kalman
    python benchmarks/bench_hmr.py seeds       # fish and mouse designs with four seeds, alone and as an ensemble
    python benchmarks/bench_hmr.py longterm    # 50 s of walking from a 2 s seed, every runs/h36m_* bundle
    python benchmarks/bench_hmr.py all

``animals`` evaluates the bundles in ``runs/<experiment>`` and trains the
missing ones first (``labpipe train benchmarks/experiments/<name>.toml -o
runs/<name>`` does the same by hand, with a progress bar).
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch

from labpipe.bundle import load_bundle
from labpipe.datasets import build_data
from labpipe.evaluate import evaluate_model, format_table, horizon_frames
from labpipe.experiment import load_experiment
from labpipe.models import build_model
from labpipe.runner import run_experiment

sys.path.insert(0, str(Path(__file__).resolve().parent))
from report import write_section  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
EXPERIMENTS = REPO / "benchmarks" / "experiments"
RUNS = REPO / "runs"
DOC = REPO / "docs" / "benchmarks.md"

PAPER_TABLE1_ZV = {
    "greeting": [0.54, 0.89, 1.30, 1.49, 1.79, 1.74, 1.77, 1.80],
    "posing": [0.28, 0.57, 1.13, 1.37, 1.81, 2.14, 2.23, 2.78],
    "walkingdog": [0.60, 0.98, 1.36, 1.50, 1.74, 1.80, 1.87, 1.96],
    "walking": [0.39, 0.68, 0.99, 1.15],
}
PAPER_TABLE1_HMR = {
    "greeting": [0.52, 0.85, 1.25, 1.40, 1.65, 1.62, 1.67, 1.73],
    "posing": [0.24, 0.53, 1.12, 1.42, 1.75, 1.89, 2.02, 2.50],
    "walkingdog": [0.55, 0.87, 1.20, 1.36, 1.65, 1.70, 1.77, 1.84],
}
RES_GRU_PUBLISHED = {  # Martinez et al.'s Res-GRU, 80-400 ms, as the HMR issue quotes it
    "walking": [0.28, 0.49, 0.72, 0.81],
    "eating": [0.23, 0.39, 0.62, 0.76],
    "smoking": [0.33, 0.61, 1.05, 1.15],
}
#: seeds of the reported animal models: the experiment's own first, then three more (bundles runs/<name>_seed<k>)
ANIMAL_SEEDS = (123456789, 987654321, 11, 12)
#: the animal designs trained with every seed: the reported ones, and the fish with the mouse's training recipe
SEED_DESIGNS = {"mouse": ("mouse_hmr_canonical_small_ema",), "fish": ("fish_hmr_canonical", "fish_hmr_canonical_hw_ema")}
#: frames between test windows on the whole test subject (about 200 windows each)
DENSE_STRIDE = {"mouse": 5, "fish": 10}
#: validation windows the animal candidates are compared on (_animal_selection)
ANIMAL_VALIDATION = 2048
PAPER_TABLE2_HMR = {
    "fish": [0.40, 0.48, 0.44, 0.28, 0.13, 0.12, 0.13, 0.11],
    "mouse": [0.39, 0.44, 0.56, 0.63, 0.69, 0.68, 0.67, 0.70],
}


def header() -> str:
    n = torch.get_num_threads()
    return (f"Measured on {platform.machine()}, {n} torch thread{'s' if n != 1 else ''}, Python "
            f"{platform.python_version()}, torch {torch.__version__}, {time.strftime('%Y-%m-%d')}.")


def speed() -> str:
    lines = [header(), ""]
    torch.set_num_threads(1)
    rows = ["| model | D | p50 ms | p99 ms |", "|---|---|---|---|"]
    for kind in ("hmr", "res_gru", "kalman", "ensemble"):
        for d, name in ((12, "mouse"), (60, "fish")):
            # ensemble: four HMRs of the default size, as `labpipe ensemble` of four seeds builds
            params = {"members": [{"kind": "hmr", "config": {"input_size": d}}] * 4} if kind == "ensemble" else {}
            m = build_model(kind, input_size=d, **params).eval()
            x = torch.randn(1, 50, d)
            with torch.inference_mode():
                for _ in range(20):
                    m(x, 10)
                ts = []
                for _ in range(300):
                    t = time.perf_counter()
                    m(x, 10)
                    ts.append((time.perf_counter() - t) * 1000)
            label = "ensemble of 4 hmr" if kind == "ensemble" else kind
            rows.append(f"| {label} | {d} ({name}) | {np.percentile(ts, 50):.2f} | {np.percentile(ts, 99):.2f} |")
    lines += ["Forward pass for one 50-frame window at batch 1, 10 frames ahead, 1 thread (300 runs):", "", *rows, ""]
    torch.set_num_threads(max(1, torch.get_num_threads()))
    torch.set_num_threads(2)
    rows = ["| model | windows/s |", "|---|---|"]
    for kind in ("hmr", "res_gru"):
        m = build_model(kind, input_size=12)
        opt = torch.optim.Adam(m.parameters(), 1e-3)
        x = torch.randn(16, 60, 12)
        t = time.perf_counter()
        n = 20
        for _ in range(n):
            loss = ((m(x[:, :50], 10) - x[:, 50:]) ** 2).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
        rows.append(f"| {kind} | {16 * n / (time.perf_counter() - t):.0f} |")
    lines += ["Training throughput, mouse size (D = 12), batch 16, 50 in / 10 out, 2 threads:", "", *rows]
    return "\n".join(lines)


def protocol() -> str:
    exp = load_experiment(EXPERIMENTS / "h36m_hmr.toml", {"data.actions": ["walking"]})
    data = build_data(exp)
    res = evaluate_model(build_model("zero_velocity", input_size=data.input_size), data, 50, 100)
    table = format_table({a: res[a] for a in PAPER_TABLE1_ZV}, data.fps, "euler", paper=PAPER_TABLE1_ZV)
    return "\n".join([
        header(), "",
        "Zero-velocity (repeat the last observed pose) on the 8 SRNN windows of subject 5, mean Euler-angle "
        "error as Martinez et al.'s protocol defines it; the paper's rows beside ours. Command: "
        "`labpipe evaluate benchmarks/experiments/h36m_hmr.toml --model zero_velocity` "
        "(pinned by tests/test_evaluate_cli.py).", "", table,
    ])


def animals(train_missing: bool) -> str:
    """Every fish/mouse experiment with a bundle in runs/, beside the non-learned baselines."""
    from labpipe.protocols import liex as P

    parts = [header(), ""]
    for species in ("mouse", "fish"):
        base = load_experiment(EXPERIMENTS / f"{species}_hmr.toml")
        base_data = build_data(base)
        t_out = base.windows.test_output
        results = _animal_baselines(species, base_data, t_out)
        trained = []
        for path in sorted(EXPERIMENTS.glob(f"{species}_*.toml")):
            exp = load_experiment(path)
            if exp.protocol != "liex":  # e.g. the same animals through the sessions protocol: other test windows
                continue
            bundle_dir = RUNS / exp.name
            data = base_data if exp.data.get("features", "lie") == "lie" else build_data(exp)
            if not (bundle_dir / "model.json").exists():
                if not train_missing:
                    continue
                run_experiment(exp, bundle_dir, data=data)
            bundle = load_bundle(bundle_dir)
            results[exp.name] = evaluate_model(bundle.build(), data, 50, t_out)[species]
            m = bundle.metrics
            trained.append(f"- `{exp.name}` ({exp.data.get('features', 'lie')} features, {bundle.kind} "
                           f"{bundle.model_config.get('hidden_size', '')}): `labpipe train {path.relative_to(REPO)} "
                           f"-o runs/{exp.name}`; best epoch {m.get('best_epoch', -1) + 1} of {len(bundle.curve)}"
                           f"{_best_validation(bundle, exp)}, "
                           f"{m.get('train_wall_s', 0) / 60:.1f} min at {m.get('train_windows_per_s', 0):.0f} windows/s.")
        units = "mm" if species == "mouse" else "au"
        probe = _reference_metric_probe(base, species)
        candidates = _animal_candidates(species, False)
        reported = "none (no seed bundles in runs/)"
        if candidates:
            models = {label: _build(folders) for label, (_, folders) in candidates.items()}
            reported, _ = _animal_selection(species, models)
            design, folders = candidates[reported]
            if folders == [RUNS / design] and design in results:  # the experiment's own seed: its row is above
                reported = design
            else:
                can = build_data(load_experiment(EXPERIMENTS / f"{design}.toml"))
                results[reported] = evaluate_model(models[reported], can, 50, t_out)[species]
        paper = {name: PAPER_TABLE2_HMR[species] for name in (f"{species}_hmr", reported) if name in results}
        parts += [
            f"### {species}: test subject {P.SPLITS[species].test}, {len(base_data.test[species])} windows, "
            f"50 frames in, {t_out} out", "", *trained, "",
            f"Reported {species} model: `{reported}`, the lowest zero-velocity-relative validation error among "
            f"the seeds and seed ensembles of {', '.join(f'`{d}`' for d in SEED_DESIGNS[species])} (the seed-spread "
            f"section has the rule and every candidate). Every design tried is listed; each one's test rows were "
            f"seen when it finished, so the order of the designs was informed by them.", "",
            format_table(results, base_data.fps, "mpjpe", title=f"mean per-joint position error ({units})"), "",
            format_table(results, base_data.fps, "reference", title="the reference's Table 2 metric (rad)", paper=paper), "",
            "How the reference metric treats forecasts that are almost exact (the ground truth itself, slightly "
            "disturbed; position error in " + units + "):", "",
            format_table(probe, base_data.fps, "reference", title="reference metric of disturbed ground truth (rad)"), "",
            format_table(probe, base_data.fps, "mpjpe", title=f"their position error ({units})"), "",
        ]
    parts.append(
        "Rows: `zero_velocity`, `constant_velocity` and `kalman` extrapolate the reference's vector (lie features); "
        "zero-velocity is the same forecast in every feature space. `constant_velocity (canonical)` and "
        "`kalman (canonical)` extrapolate the heading-canonical features instead (unwrapped yaw, pitch, body "
        "shape in the heading frame), where velocities do not jump, and are much stronger at short horizons. "
        "Validation for every trained row comes from held-out blocks of the training subjects, never the test "
        "subject.\n\n"
        "The reference metric: per window, the L2 norm over joints 2..J-2 (dims 6..D-1 whose std over the "
        "window exceeds 1e-4) of the difference of the reference's local rotation vectors, in radians, "
        "averaged over the 8 windows (hmr-reference.md section 7). It leaves out the first two joints and "
        "does not accumulate: judge forecasts by the position error above. Models trained on transport or "
        "canonical features are scored on it by converting their predicted poses to the reference's vector. "
        "That vector measures every bone against the world x-axis and is ill-conditioned where bones point "
        "near -x (a fifth of the fish test frames): the probe tables show true poses disturbed by about 3 "
        "units scoring worse than zero-velocity, which copies the last observed vector exactly. A forecast "
        "that is better in positions can therefore be much worse on this metric, as the canonical rows are."
    )
    return "\n".join(parts)


def _animal_baselines(species: str, base_data, t_out: int, overrides: dict | None = None) -> dict[str, dict[str, list[float]]]:
    """Zero-velocity, constant velocity and Kalman on the reference's vector (``base_data``), and the same
    extrapolators in the smooth canonical features, where they are stronger baselines (``overrides`` applied
    to the canonical experiment too, e.g. its test windows)."""
    results = {}
    for kind in ("zero_velocity", "constant_velocity", "kalman"):
        model = build_model(kind, input_size=base_data.input_size)
        results[kind] = evaluate_model(model, base_data, 50, t_out)[species]
    canonical = EXPERIMENTS / f"{species}_hmr_canonical.toml"
    if canonical.exists():
        can_data = build_data(load_experiment(canonical, overrides))
        for kind in ("constant_velocity", "kalman"):
            model = build_model(kind, input_size=can_data.input_size)
            results[f"{kind} (canonical)"] = evaluate_model(model, can_data, 50, t_out)[species]
    return results


def _seed_folders(name: str, train_missing: bool, data=None) -> list[tuple[int, Path]]:
    """(seed, bundle folder) of every trained seed of experiment ``name``; trains the missing ones if asked."""
    path = EXPERIMENTS / f"{name}.toml"
    found = []
    for k, seed in enumerate(ANIMAL_SEEDS, start=1):
        folder = RUNS / (name if k == 1 else f"{name}_seed{k}")
        if not (folder / "model.json").exists():
            if not train_missing:
                continue
            run_experiment(load_experiment(path, {"experiment.seed": seed}), folder, data=data)
        found.append((seed, folder))
    return found


def _misses(rows: dict, baselines: dict, cols) -> list[str]:
    """Per row, a line naming every horizon where it is not below the best baseline (to two decimals)."""
    best = {ms: min(round(b["mpjpe"][k], 2) for b in baselines.values()) for ms, k in cols}
    lines = []
    for label, r in rows.items():
        misses = [f"{ms} ms ({r['mpjpe'][k]:.2f} against {best[ms]:.2f})" for ms, k in cols
                  if round(r["mpjpe"][k], 2) >= best[ms]]
        lines.append(f"- {label}: " + (f"not below the best baseline at {', '.join(misses)}" if misses
                                       else "below every baseline at every horizon"))
    return lines


def _animal_candidates(species: str, train_missing: bool) -> dict[str, tuple[str, list[Path]]]:
    """Label -> (design, bundle folders) of every seed of every SEED_DESIGNS design, and of each design's
    ensemble of its seeds; trains missing seeds if asked."""
    out = {}
    for name in SEED_DESIGNS[species]:
        path = EXPERIMENTS / f"{name}.toml"
        folders = _seed_folders(name, train_missing, build_data(load_experiment(path)) if train_missing else None)
        for seed, folder in folders:
            out[f"{name} seed {seed}"] = (name, [folder])
        if len(folders) > 1:
            out[f"{name} ensemble of the {len(folders)}"] = (name, [f for _, f in folders])
    return out


def _build(folders: list[Path]) -> torch.nn.Module:
    """One bundle's model, or the ensemble of several."""
    from labpipe.ensemble import ensemble_bundle

    bundles = [load_bundle(f) for f in folders]
    return bundles[0].build() if len(bundles) == 1 else ensemble_bundle(bundles, [str(f) for f in folders]).build()


def _animal_selection(species: str, models: dict[str, torch.nn.Module]) -> tuple[str, str]:
    """The candidate with the lowest zero-velocity-relative position error on common validation windows,
    and a markdown line per candidate. Test windows play no part.

    The score: ANIMAL_VALIDATION windows of 50 + 25 frames drawn once (generator seed 0) from the held-out
    blocks of the training subjects, the same for every candidate; each predicted frame's mean joint distance
    (in mean bone lengths) weighted by 1 / zero-velocity's there on the training data, the weighted mean
    divided by zero-velocity's own on these windows: about the mean over the 25 frames of the error as a
    fraction of zero-velocity's (1 is zero-velocity), the form of the issue's bar (below the baselines at
    every horizon). Every candidate is scored the same way whatever loss it was trained with.
    """
    from labpipe.train import sample_windows, validation_loss, zero_velocity_frame_weights

    data = build_data(load_experiment(EXPERIMENTS / f"{species}_hmr_canonical.toml"))  # the designs share it
    t_out = 25
    rng = np.random.default_rng(0)
    w = data.window_transform(sample_windows(data.validation, 50 + t_out, ANIMAL_VALIDATION, rng), 50)
    windows = torch.from_numpy(np.ascontiguousarray(w, dtype=np.float32))
    frame_w = zero_velocity_frame_weights(data, 50, t_out, seed=0, loss="position")
    scores = {n: validation_loss(m, windows, 50, "position", None, data.positions_torch, frame_w)
              for n, m in models.items()}
    zv = validation_loss(build_model("zero_velocity", input_size=data.input_size), windows, 50, "position", None,
                         data.positions_torch, frame_w)
    best = min(scores, key=scores.get)
    lines = [f"- `{n}`: {v / zv:.4f}{' (selected)' if n == best else ''}" for n, v in scores.items()]
    return best, "\n".join(lines)


def seeds(train_missing: bool) -> str:
    """Every design of SEED_DESIGNS trained with every seed of ANIMAL_SEEDS, alone and as one ensemble, beside
    the baselines, on the reference's 8 test windows and on windows all along the test subject."""
    from labpipe.protocols import liex as P

    parts = [header(), "",
             "Each design's experiment trained with four seeds, everything else the same (the training draws, the "
             "dropout masks and the validation windows follow the seed), and the four as one ensemble: the mean "
             "of their forecasts (`labpipe ensemble`). Baselines as in the Table 2 section: zero-velocity, "
             "constant velocity and Kalman, in the reference's vector and in the canonical features. Each is "
             "measured twice: on the reference's 8 test windows (Table 2), and on a window every few frames of "
             "the whole test subject (`[data] test_stride`), where a difference of a per cent is not the "
             "sampling noise of 8 windows.", ""]
    for species in ("mouse", "fish"):
        candidates = _animal_candidates(species, train_missing)
        if not candidates:
            continue
        models = {label: _build(folders) for label, (_, folders) in candidates.items()}
        selected, selection = _animal_selection(species, models)
        parts += [f"### {species}", ""]
        for name in SEED_DESIGNS[species]:
            path = EXPERIMENTS / f"{name}.toml"
            folders = _seed_folders(name, False)
            more = "; ".join(f"`labpipe train {path.relative_to(REPO)} --set experiment.seed={s} -o "
                             f"{f.relative_to(REPO)}`" for s, f in folders[1:])
            parts += [f"- `{name}`: other seeds {more}; ensemble `labpipe ensemble "
                      + " ".join(str(f.relative_to(REPO)) for _, f in folders) + f" -o runs/{name}_ensemble`."]
        parts += ["", f"**Selection** (the model the Table 2 section reports): the lowest zero-velocity-relative "
                      f"position error on {ANIMAL_VALIDATION} validation windows of 75 frames drawn once from the "
                      f"held-out blocks of the training subjects, the same for every candidate (each frame's "
                      f"error weighted by 1 / zero-velocity's there on the training data, averaged over 25 "
                      f"frames, as a fraction of zero-velocity's own score: below 1 is better than "
                      f"zero-velocity; the test windows play no part; this rule was written after the test rows "
                      f"below were seen):", "",
                  selection, ""]
        stride = DENSE_STRIDE[species]
        test_sets = {"the reference's test windows": {},
                     f"every {stride} frames of {P.SPLITS[species].test}": {"data.test_stride": stride}}
        units = "mm" if species == "mouse" else "au"
        for title, overrides in test_sets.items():
            exp = load_experiment(EXPERIMENTS / f"{SEED_DESIGNS[species][0]}.toml", overrides)
            data = build_data(exp)  # the designs share features and test windows
            t_out = exp.windows.test_output
            base = build_data(load_experiment(EXPERIMENTS / f"{species}_hmr.toml", overrides))
            baselines = _animal_baselines(species, base, t_out, overrides)
            rows = {label: evaluate_model(m, data, 50, t_out)[species] for label, m in models.items()}
            cols = horizon_frames(data.fps, available=len(next(iter(rows.values()))["mpjpe"]))
            parts += [format_table(rows | baselines, data.fps, "mpjpe",
                                   title=f"mean per-joint position error ({units}), {title} "
                                         f"({len(data.test[species])} windows)"), "",
                      "Against the best baseline at each horizon:", "", *_misses(rows, baselines, cols), ""]
    return "\n".join(parts).rstrip()


def _best_validation(bundle, exp) -> str:
    """', validation X (loss)' of the bundle's best epoch."""
    vals = [c["validation"] for c in bundle.curve]
    if not vals:
        return ""
    t = exp.training
    what = t.loss + (", frames relative to zero-velocity" if t.horizon_weighting == "zero_velocity" else "")
    return f", best validation {min(vals):.4f} ({what})"


def _reference_metric_probe(exp, species: str) -> dict[str, dict[str, list[float]]]:
    """The reference metric of the true future poses turned by 2 degrees about z, or with 2 units of noise."""
    from labpipe.metrics import mpjpe
    from labpipe.protocols import liex as P

    feats, pos = P.test_windows(exp.resolve(exp.data["root"]), species)
    n_in = P.SPLITS[species].n_in
    truth, gt = pos[:, n_in:], feats[:, n_in:]
    a = np.deg2rad(2.0)
    rz = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
    noisy = truth + np.random.default_rng(0).normal(scale=2.0, size=truth.shape)
    out = {}
    for name, x in (("truth turned by 2 degrees", truth @ rz.T), ("truth + N(0, 2) noise per coordinate", noisy)):
        out[name] = {"reference": list(P.reference_error(P.rotation_features(x), gt)), "mpjpe": list(mpjpe(x, truth))}
    return out


#: one model on all 15 actions each; a design and its other seeds side by side, in the order they were tried (last first)
H36M_EXPERIMENTS = ("h36m_hmr_radians_reg_h200", "h36m_hmr_radians_reg_h200_seed2", "h36m_hmr_radians_reg_h200_seed3",
                    "h36m_hmr_radians_reg_h200_seed4", "h36m_hmr_radians_reg_h200_seed5",
                    "h36m_hmr_radians_reg",
                    "h36m_hmr_radians_reg_seed2",
                    "h36m_hmr_radians_decay", "h36m_hmr_radians_hw", "h36m_hmr_radians", "h36m_hmr_radians_seed2",
                    "h36m_hmr_zero_ema", "h36m_hmr_zero_ema_seed2", "h36m_hmr")
#: the design whose rows are printed in full, with its other seeds: the lowest validation loss among the seed-1 runs
#: that share one validation loss (radians, no horizon weighting: h36m_hmr_radians, _decay, _reg, _reg_h200)
H36M_CHOSEN = ("h36m_hmr_radians_reg_h200", "h36m_hmr_radians_reg_h200_seed2", "h36m_hmr_radians_reg_h200_seed3",
               "h36m_hmr_radians_reg_h200_seed4", "h36m_hmr_radians_reg_h200_seed5")
#: ensembles of the chosen design's first n seeds that are selection candidates (three: the first ensemble tried;
#: all five: added with seeds 4 and 5, before their results were known)
H36M_ENSEMBLES = (3, 5)
#: windows of the common validation set on which the chosen design's seeds are compared (each seed's own
#: validation windows follow its seed, so their losses cannot be compared)
H36M_SEED_VALIDATION = 2048


def _seed_selection(models: dict[str, torch.nn.Module], data) -> tuple[str, str]:
    """The candidate (a seed, or an ensemble of seeds) with the lowest loss on one set of validation windows
    (held-out blocks of the training subjects, drawn with generator seed 0), and a markdown line per candidate.
    Test rows play no part in the choice."""
    from labpipe.train import sample_windows, validation_loss

    rng = np.random.default_rng(0)
    windows = torch.from_numpy(sample_windows(data.validation, 60, H36M_SEED_VALIDATION, rng))
    weights = torch.as_tensor(data.loss_weights)
    losses = {n: validation_loss(m, windows, 50, "linearized", weights) for n, m in models.items()}
    best = min(losses, key=losses.get)
    lines = [f"- `{n}`: {v:.4f}{' (selected)' if n == best else ''}" for n, v in losses.items()]
    return best, "\n".join(lines)


def _h36m_verdicts(results: dict, zv: dict, fps: float) -> str:
    """Per model: the mean Euler error of every action, and where it is not better than the bar.

    The bar of the issue: on Greeting, Posing and Walking Dog the mean over the eight horizons at most the
    paper's HMR and no horizon worse than zero-velocity (compared as the tables print them, to two decimals);
    on Walking, Eating and Smoking every 80-400 ms figure at most Res-GRU's published one.
    """
    cols = [k for _, k in horizon_frames(fps)]
    actions = list(zv)
    lines = ["| model | " + " | ".join(actions) + " | short of the bar |", "|---" * (len(actions) + 2) + "|"]
    for name, res in results.items():
        cells, misses = [], []
        for a in actions:
            ours = np.round([res[a]["euler"][k] for k in cols], 2)
            mean = float(np.mean([res[a]["euler"][k] for k in cols]))
            cells.append(f"{mean:.3f}")
            if a in PAPER_TABLE1_HMR:
                if round(mean, 3) > round(float(np.mean(PAPER_TABLE1_HMR[a])), 3):
                    misses.append(f"{a} mean")
                base = np.round([zv[a]["euler"][k] for k in cols], 2)
                misses += [f"{a} {ms} ms vs zero-velocity" for (ms, _), o, b in zip(horizon_frames(fps), ours, base)
                           if o > b]
            elif a in RES_GRU_PUBLISHED:
                misses += [f"{a} {ms} ms vs Res-GRU" for (ms, _), o, b in zip(horizon_frames(fps), ours,
                                                                            RES_GRU_PUBLISHED[a]) if o > b]
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {'; '.join(misses) or 'none'} |")
    paper = [f"{np.mean(PAPER_TABLE1_HMR[a]):.3f}" if a in PAPER_TABLE1_HMR else "–" for a in actions]
    lines.append("| HMR paper | " + " | ".join(paper) + " | |")
    zero = [f"{np.mean([zv[a]['euler'][k] for k in cols]):.3f}" for a in actions]
    lines.append("| zero-velocity | " + " | ".join(zero) + " | |")
    return "\n".join(lines)


def h36m() -> str:
    """Every all-actions Human3.6M bundle in runs/: a summary of each, the chosen design in full."""
    present = [n for n in H36M_EXPERIMENTS if (RUNS / n / "model.json").exists()]
    if not present:
        return ("No bundle in runs/; train one with `labpipe train benchmarks/experiments/h36m_hmr.toml "
                "-o runs/h36m_hmr` (or any of " + ", ".join(H36M_EXPERIMENTS) + ").")
    exp = load_experiment(EXPERIMENTS / f"{present[0]}.toml")
    data = build_data(exp)  # the same data for each: they differ in model and training only
    zv = evaluate_model(build_model("zero_velocity", input_size=data.input_size), data, 50, 100)
    results, models, bundles, notes = {}, {}, {}, []
    for name in present:
        bundle = bundles[name] = load_bundle(RUNS / name)
        models[name] = bundle.build()
        results[name] = evaluate_model(models[name], data, 50, 100)
        m, trained = bundle.metrics, load_experiment(EXPERIMENTS / f"{name}.toml")
        notes.append(f"- `{name}`: `labpipe train benchmarks/experiments/{name}.toml -o runs/{name}`; hidden "
                     f"{bundle.model_config.get('hidden_size')}, {len(bundle.curve)} epochs of 500 batches of 16, "
                     f"best epoch {m.get('best_epoch', -1) + 1}{_best_validation(bundle, trained)}, "
                     f"{m.get('train_wall_s', 0) / 60:.0f} min.")
    shown = [n for n in H36M_CHOSEN if n in results] or present[:1]
    ensembles = []
    for count in H36M_ENSEMBLES:  # the chosen design's seeds as one model: the mean of their forecasts
        if count > len(shown):
            continue
        from labpipe.ensemble import ensemble_bundle

        members = shown[:count]
        name = f"{shown[0]}_ensemble{count}"
        models[name] = ensemble_bundle([bundles[n] for n in members], [f"runs/{n}" for n in members]).build()
        results[name] = evaluate_model(models[name], data, 50, 100)
        notes.insert(len(ensembles), f"- `{name}`: the mean of the forecasts of " + ", ".join(f"`{n}`" for n in members)
                     + f" (`labpipe ensemble {' '.join(f'runs/{n}' for n in members)} -o runs/{name}`).")
        ensembles.append(name)
    shown = [*ensembles, *shown]
    selected, selection = _seed_selection({n: models[n] for n in shown}, data)
    shown = [selected] + [n for n in shown if n != selected]  # the '(paper)' rows sit under the selected seed
    rows = {}
    for action in zv:
        for name in shown:
            rows[f"{action} {name}"] = results[name][action]
        rows[f"{action} zero-velocity"] = zv[action]
    paper = {f"{a} {shown[0]}": v for a, v in PAPER_TABLE1_HMR.items()}
    paper.update({f"{a} {shown[0]}": v for a, v in RES_GRU_PUBLISHED.items()})
    return "\n".join([
        header(), "",
        "One model per experiment on all 15 actions of S1, S6, S7, S8, S9, S11; validation from held-out blocks "
        "of those subjects; test on S5's SRNN windows (8 per action). Every design tried is listed, most recent "
        "first; each one's test rows were seen when it finished, so the order of the designs was informed by them. "
        "The full tables show the design with the lowest validation loss among the seed-1 runs that share one "
        "validation loss (the radians designs without horizon weighting), with its other seeds and their "
        "ensembles.", "",
        *notes, "",
        f"**Seed selection.** The reported model is the one of that design's seeds and seed ensembles with the "
        f"lowest linearized loss on {H36M_SEED_VALIDATION} validation windows of 60 frames drawn once (generator "
        f"seed 0) from the held-out blocks of the training subjects, the same windows for every candidate; the "
        f"test windows play no part in it (the test rows of the three-seed ensemble were seen before it became a "
        f"candidate; seeds 4 and 5 and the five-seed ensemble were made candidates before they were trained):", "",
        selection, "",
        "**mean Euler-angle error over the eight horizons, per action, and where each model misses the bar**", "",
        "The bar (the HMR issue): on Greeting, Posing and Walking Dog the mean at most the HMR paper's and no "
        "horizon worse than zero-velocity, as the tables print them (two decimals); on Walking, Eating and "
        "Smoking, 80-400 ms at most Res-GRU's published errors.", "",
        _h36m_verdicts(results, zv, data.fps), "",
        "The '(paper)' rows below are the HMR paper's HMR row for Greeting, Posing and Walking Dog, and Res-GRU's "
        "published 80-400 ms figures for Walking, Eating and Smoking.", "",
        format_table(rows, data.fps, "euler", title="mean Euler-angle error (Martinez protocol)", paper=paper), "",
        format_table(rows, data.fps, "mpjpe_mm", title="mean per-joint position error, body-centred (mm)"),
    ])


def longterm() -> str:
    """50 s of walking from a 2 s seed, every Human3.6M bundle in runs/ beside zero-velocity."""
    from labpipe.evaluate import summary
    from labpipe.io.h36m import expmap_to_positions
    from labpipe.longterm import assess, joint_speeds, rollout
    from labpipe.protocols import h36m as P
    from labpipe.skeleton import load_skeleton

    exp = load_experiment(EXPERIMENTS / "h36m_hmr.toml")
    root = exp.resolve(exp.data["root"])
    walk = P.load_sequences(root, (P.TEST_SUBJECT,), ("walking",))[(P.TEST_SUBJECT, "walking", 1)]
    sk = load_skeleton("h36m-32")
    recorded = expmap_to_positions(walk, sk, root="origin")
    ref_lengths = np.linalg.norm(sk.offsets, axis=1)
    ref_lengths[sk.parents < 0] = 0.0
    seed_frames, frames = 50, 1250
    walking = build_data(load_experiment(EXPERIMENTS / "h36m_walking_hmr.toml"))  # S5 walking's SRNN windows
    zv_walking = summary(evaluate_model(build_model("zero_velocity", input_size=walking.input_size), walking, 50, 100),
                         walking.fps)["walking"]["euler"]
    all_actions: dict[str, bool] = {}  # the all-actions Table 1 models: frozen or not
    rows = ["| model | frames | max bone-length rel. error | mean speed last 10 s (mm/s) | recorded mean | max speed | "
            "2 x recorded max | frozen | exploded | mean speed per 10 s (mm/s) | S5 walking Euler error 80 / 160 / 320 / 400 / 1000 ms |",
            "|---|---|---|---|---|---|---|---|---|---|---|"]
    candidates = [("zero_velocity", None)] + [(p.name, p) for p in sorted(RUNS.glob("h36m_*")) if (p / "model.json").exists()]
    member_data: dict[str, object] = {}  # experiment name -> its data with S5 walking as the test set
    for name, path in candidates:
        if path is None:
            stats = P.NormStats.from_sequences([walk])
            model = build_model("zero_velocity", input_size=len(stats.dims_to_use))
        else:
            bundle = load_bundle(path)
            stats = P.NormStats.from_dict(bundle.features["norm"])
            model = bundle.build()
        seed = stats.normalize(walk[:seed_frames])
        pred = stats.unnormalize(rollout(model, seed, frames).astype(np.float64))
        euler = bundle.metrics.get("test", {}).get("walking", {}).get("euler") if path is not None else zv_walking
        if path is not None and bundle.kind == "ensemble":  # no metrics of its own: its members' experiment's
            member = bundle.experiment["experiment"]["name"]
            if member not in member_data:  # ensembles of one design share its (slow to build) walking windows
                member_data[member] = build_data(load_experiment(EXPERIMENTS / f"{member}.toml",
                                                                 {"data.test_actions": ["walking"]}))
            d = member_data[member]
            euler = summary(evaluate_model(model, d, 50, 100), d.fps)["walking"]["euler"]
        short = " / ".join(f"{euler[str(ms)]:.2f}" for ms in (80, 160, 320, 400, 1000)) if euler else "–"
        positions = expmap_to_positions(pred, sk, root="origin")
        r = assess(positions, recorded, sk.parents, ref_lengths, P.FPS)
        speed = joint_speeds(positions, P.FPS).mean(axis=1)  # (T - 1,) mean over joints
        block = int(10 * P.FPS)
        profile = " / ".join(f"{speed[k : k + block].mean():.0f}" for k in range(0, len(speed), block))
        if name.startswith("h36m_") and not name.startswith("h36m_walking"):
            all_actions[name] = r.frozen
        rows.append(f"| {name} | {r.frames} | {r.bone_length_rel_error:.1e} | {r.last_10s_mean_speed:.0f} | "
                    f"{r.recorded_mean_speed:.0f} | {r.max_speed:.0f} | {2 * r.recorded_max_speed:.0f} | "
                    f"{'yes' if r.frozen else 'no'} | {'yes' if r.exploded else 'no'} | {profile} | {short} |")
    notes = (
        "Bundles: `labpipe train benchmarks/experiments/<name>.toml -o runs/<name>` (walking of S1, S6, S7, S8, S9, "
        "S11; validation from held-out blocks of those). `h36m_walking_hmr` is trained on 1 s outputs, "
        "`h36m_walking_hmr_2s` on 2 s (the one change, made after the first slowed to 213 mm/s over its last 20 s); "
        "`h36m_walking_res_gru` (hidden 256) and `h36m_walking_lstm3lr` (3 x 256) are the baselines at widths this "
        "CPU trains in minutes (the papers: 1024 and 1000). Other `h36m_*` rows are the all-actions Table 1 models "
        f"(trained on 10-frame outputs): {sum(all_actions.values())} of {len(all_actions)} freeze"
        + (f", all but {', '.join(f'`{n}`' for n, f in all_actions.items() if not f)}" if not all(all_actions.values())
           else "") + ". Every model here predicts exponential maps, so forward "
        "kinematics keeps every bone length whatever it predicts; only coordinate models (XYZ) could break them. "
        "Frozen: mean joint speed over the last 10 s below half the recording's; exploded: non-finite or faster "
        "than twice the recording's fastest joint.")
    return "\n".join([header(), "", f"Subject 5 walking (subaction 1) at 25 fps: a {seed_frames}-frame (2 s) seed, then "
                       f"{frames} predicted frames (50 s); positions by exp-map FK, body-centred.", "", notes, "",
                       *rows])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("part", choices=["speed", "protocol", "animals", "seeds", "h36m", "longterm", "all"])
    ap.add_argument("--no-train", action="store_true", help="animals, seeds: only evaluate existing bundles")
    ap.add_argument("--no-write", action="store_true")
    args = ap.parse_args()
    todo = ["speed", "protocol", "animals", "seeds", "h36m", "longterm"] if args.part == "all" else [args.part]
    titles = {"speed": "HMR: model speed", "protocol": "HMR: the Human3.6M protocol (zero-velocity proof)",
              "animals": "HMR: fish and mouse forecasts (Table 2)", "seeds": "HMR: fish and mouse, seed spread",
              "longterm": "HMR: long-term walking (50 s)", "h36m": "HMR: Human3.6M (Table 1)"}
    for part in todo:
        text = {"speed": speed, "protocol": protocol, "animals": lambda: animals(not args.no_train),
                "seeds": lambda: seeds(not args.no_train), "longterm": longterm, "h36m": h36m}[part]()
        print(text, "\n")
        if not args.no_write:
            write_section(DOC, f"hmr-{part}", titles[part], text)


if __name__ == "__main__":
    main()
