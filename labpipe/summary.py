"""Human-readable descriptions of sessions and skeletons (for ``labpipe info``)."""

from __future__ import annotations

import numpy as np

from labpipe.fit import residual_summary
from labpipe.session import Session
from labpipe.skeleton import Skeleton


def describe_skeleton(sk: Skeleton) -> str:
    """One line: name, joints, shape of the tree, units, frame rate."""
    shape = "chain" if sk.is_chain() else f"tree, {len(sk.roots)} root{'s' if len(sk.roots) > 1 else ''}"
    return f"{sk.name}: {sk.n_joints} joints ({shape}), {sk.species or 'unspecified species'}, units {sk.units}, {sk.fps:g} fps"


def describe_session(s: Session, source: str = "") -> str:
    """A multi-line summary of what a session holds."""
    kp = s.keypoints
    valid = np.isfinite(kp).all(axis=-1)
    lines = []
    if source:
        lines.append(f"file:        {source}")
    lines += [
        f"frames:      {s.n_frames} at {s.fps:g} fps ({s.duration:.2f} s)",
        f"individuals: {s.n_individuals} ({', '.join(s.individuals)})",
        f"skeleton:    {describe_skeleton(s.skeleton)}",
        f"space:       {s.n_dims}-D, units {s.units}",
        f"missing:     {100.0 * (1 - valid.mean()):.2f} % of points",
    ]
    if np.isfinite(s.confidence).any():
        c = s.confidence[np.isfinite(s.confidence)]
        lines.append(f"confidence:  {c.min():.3g} .. {c.max():.3g} (median {np.median(c):.3g})")
    else:
        lines.append("confidence:  none in source")
    if np.any(valid):
        lo = np.nanmin(kp, axis=(0, 1, 2))
        hi = np.nanmax(kp, axis=(0, 1, 2))
        rng = ", ".join(f"{a} {l:.4g}..{h:.4g}" for a, l, h in zip("xyz", lo, hi))
        lines.append(f"extent:      {rng}")
    if s.extras:
        lines.append("extras:      " + ", ".join(f"{k} {tuple(v.shape)}" for k, v in s.extras.items()))
    if s.fit is not None:
        r = residual_summary(s.fit, s.units)
        lines.append(f"fit:         {s.fit.frames} frames; residual mean {r.get('mean', float('nan')):.4g}, "
                     f"p95 {r.get('p95', float('nan')):.4g}, max {r.get('max', float('nan')):.4g} {s.units}")
        for k, name in enumerate(s.individuals):
            bl = s.fit.bone_lengths[k]
            bones = ", ".join(f"{s.skeleton.joints[j].name} {bl[j]:.4g}" for p, j in s.skeleton.bones)
            lines.append(f"bones [{name}]: {bones}")
    lines.append("provenance:")
    for p in s.provenance:
        extra = {k: v for k, v in p.items() if k not in ("step", "time", "labpipe_version")}
        desc = ", ".join(f"{k}={v}" for k, v in extra.items() if not isinstance(v, (dict, list)))
        lines.append(f"  - {p.get('step')} ({p.get('time', '?')}): {desc}")
    return "\n".join(lines)


def describe_bundle(bundle: "Bundle", source: str = "") -> str:  # noqa: F821
    """What a model bundle is: kind, data, skeleton, training and test errors."""
    from labpipe.skeleton import Skeleton

    sk = Skeleton.from_toml(bundle.skeleton_toml, "<bundle>")
    exp = bundle.experiment
    if bundle.kind == "ensemble":  # one line per member: the config of each is as long as a single model's
        members = bundle.model_config.get("members", [])
        record = exp.get("ensemble", [{}] * len(members))
        model = f"ensemble of {len(members)}, the mean of their forecasts:" + "".join(
            f"\n  - {m['kind']} {m['config']} from {r.get('bundle', '?')} (seed {r.get('seed', '?')})"
            for m, r in zip(members, record))
    else:
        model = f"{bundle.kind} {bundle.model_config}"
    lines = [
        f"bundle:      {source}",
        f"model:       {model}",
        f"trained by:  labpipe {bundle.labpipe_version} on {exp.get('data', {}).get('protocol', '?')} data "
        f"({bundle.features.get('kind')}), {bundle.fps:g} fps",
        f"skeleton:    {describe_skeleton(sk)}",
        f"windows:     {exp.get('windows', {})}",
    ]
    if bundle.curve:
        best = min(bundle.curve, key=lambda c: c["validation"])
        lines.append(f"training:    {len(bundle.curve)} epochs, best validation loss {best['validation']:.4g} "
                     f"at epoch {best['epoch'] + 1}")
    for group, metrics in bundle.metrics.get("test", {}).items():
        for name, by_ms in metrics.items():
            vals = ", ".join(f"{ms} ms {v:.3g}" for ms, v in sorted(by_ms.items(), key=lambda kv: int(kv[0])))
            lines.append(f"test [{group}] {name}: {vals}")
    return "\n".join(lines)
