"""The live loop's scalar kinematics agree with the vectorised ones."""

import numpy as np
import pytest

from labpipe.kinematics import forward_kinematics, inverse_kinematics
from labpipe.live.chain import ChainOrder, params_positions, pose_params

TREES = {
    "chain": np.array([-1, 0, 1, 2, 3, 4]),
    "tree": np.array([-1, 0, 1, 1, 0, 4, 2]),
    "shuffled": np.array([2, 2, -1, 0, 1, 3]),
    "forest": np.array([-1, 0, -1, 2, 3]),
}


@pytest.mark.parametrize("frames", ["transport", "reference"])
@pytest.mark.parametrize("name", sorted(TREES))
def test_pose_params_match_inverse_kinematics(name, frames):
    parents = TREES[name]
    rng = np.random.default_rng(3)
    chain = ChainOrder(parents)
    for _ in range(20):
        pose = rng.normal(size=(len(parents), 3)) * 40.0
        ours = pose_params(pose, chain, frames)
        ref = inverse_kinematics(pose, parents, frames=frames)
        np.testing.assert_allclose(ours, ref, atol=1e-10)
        np.testing.assert_allclose(params_positions(ours, chain), pose, atol=1e-9)


def test_degenerate_bones_and_nan_like_vectorised():
    parents = TREES["chain"]
    chain = ChainOrder(parents)
    pose = np.array([[0, 0, 0], [1, 0, 0], [1, 0, 0], [0, 0, 0], [0, 2, 0], [0, 3, 0.0]])  # zero-length, folded
    np.testing.assert_allclose(pose_params(pose, chain), inverse_kinematics(pose, parents), atol=1e-12)
    pose[3] = np.nan
    ours, ref = pose_params(pose, chain), inverse_kinematics(pose, parents)
    assert np.isnan(ours[3:]).all() and np.isnan(ref[3:, 3]).all()
    np.testing.assert_allclose(ours[:3], ref[:3], atol=1e-12)


def test_params_positions_batch_matches_forward_kinematics():
    parents = TREES["tree"]
    rng = np.random.default_rng(5)
    params = np.zeros((4, 2, len(parents), 6))
    params[..., :3] = rng.normal(size=(4, 2, len(parents), 3))
    params[..., 3] = rng.uniform(1, 5, size=(4, 2, len(parents)))
    params[..., 0, 3:] = rng.normal(size=(4, 2, 3))
    params[..., 0, :3] = 0.0
    np.testing.assert_allclose(params_positions(params, ChainOrder(parents)), forward_kinematics(params, parents), atol=1e-10)


def test_root_rotation_turns_the_body_about_its_root():
    from labpipe.protocols.liex import body_frames

    parents = TREES["chain"]
    rng = np.random.default_rng(6)
    params = np.zeros((3, len(parents), 6))
    params[..., :3] = rng.normal(size=(3, len(parents), 3))
    params[..., 3] = rng.uniform(1, 5, size=(3, len(parents)))
    params[:, 0, 3:] = rng.normal(size=(3, 3))
    psi, theta = rng.uniform(-3, 3, 3), rng.uniform(-1.5, 1.5, 3)
    turn = body_frames(psi, theta)
    c, s_, ct, st = np.cos(psi), np.sin(psi), np.cos(-theta), np.sin(-theta)
    rz = np.array([[[a, -b, 0], [b, a, 0], [0, 0, 1]] for a, b in zip(c, s_)])
    ry = np.array([[[a, 0, b], [0, 1, 0], [-b, 0, a]] for a, b in zip(ct, st)])
    np.testing.assert_allclose(turn, rz @ ry, atol=1e-15)  # B = Rz(psi) Ry(-theta)
    plain = forward_kinematics(params, parents)  # (3, J, 3)
    root = plain[:, :1]
    want = root + np.einsum("nab,njb->nja", turn, plain - root)
    np.testing.assert_allclose(params_positions(params, ChainOrder(parents), root_rotation=turn), want, atol=1e-10)
