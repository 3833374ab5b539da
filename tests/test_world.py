"""The batched character world (CPU; the CUDA variants run where a GPU is present)."""

import numpy as np
import pytest
import torch

from racon_warp import quat
from racon_warp.character.kinematics import forward_kinematics_numpy
from racon_warp.sim import CharacterWorld, WorldConfig

from .conftest import CUDA


@pytest.fixture(scope="module")
def world4():
    return CharacterWorld(WorldConfig(), num_envs=4)


def test_pd_holds_rest_pose_for_4_s(world4):
    w = world4
    ids = torch.arange(4)
    w.reset(ids, *w.rest_pose(4))
    start = w.root_pos[:, 2].clone()
    for _ in range(120):  # 4 s at 30 Hz
        w.step()
        assert not w.terminated.any()
    assert torch.all(torch.abs(w.root_pos[:, 2] - start) < 0.05)


def test_zero_gains_fall_and_terminate():
    w = CharacterWorld(WorldConfig(pd_gain_scale=0.0), num_envs=2)
    w.reset(torch.arange(2), *w.rest_pose(2))
    fired = False
    for _ in range(90):  # both fall within about 0.6 s; stop stepping once both have
        w.step()
        fired = bool(w.terminated.all())
        if fired:
            break
    assert fired
    assert float(w.root_pos[:, 2].max()) < 0.6


def test_masked_reset_leaves_other_worlds_untouched(world4):
    w = world4
    skel = w.skeleton
    w.reset(torch.arange(4), *w.rest_pose(4))
    for _ in range(5):
        w.step()
    before_q = w.dof_pos.clone()
    before_body = w.body_pos.clone()
    rng = np.random.default_rng(4)
    ids = torch.tensor([1, 3])
    dofs = rng.uniform(0.5 * skel.dof_lower, 0.5 * skel.dof_upper, size=(2, skel.num_dofs))
    root_pos = np.array([[1.0, 2.0, 1.0], [-1.0, 0.5, 1.2]])
    root_rot = quat.normalize(rng.normal(size=(2, 4)))
    w.reset(ids, torch.tensor(root_pos), torch.tensor(root_rot), torch.tensor(dofs))
    for i in (0, 2):
        assert torch.equal(w.dof_pos[i], before_q[i])
        assert torch.equal(w.body_pos[i], before_body[i])
    ref_pos, _ = forward_kinematics_numpy(skel, root_pos, root_rot, dofs)
    np.testing.assert_allclose(w.body_pos[[1, 3]].numpy(), ref_pos, atol=1e-4)


def test_views_are_zero_copy(world4):
    import warp as wp

    w = world4
    assert w.root_pos.data_ptr() == wp.to_torch(w.state_0.joint_q).data_ptr()
    w.step()
    assert w.root_pos.data_ptr() == wp.to_torch(w.state_0.joint_q).data_ptr()


@pytest.mark.parametrize("bad", [dict(solver="bullet"), dict(substeps=0), dict(pd_gain_scale=-1.0)])
def test_config_rejects_bad_values(bad):
    with pytest.raises(ValueError, match="WorldConfig"):
        WorldConfig(**bad)


@pytest.mark.parametrize("num_envs", [0, -3, 2.0, True])
def test_world_rejects_bad_num_envs(num_envs):
    with pytest.raises(ValueError, match="num_envs must be a positive integer"):
        CharacterWorld(WorldConfig(), num_envs=num_envs)


def test_reset_checks_shapes(world4):
    with pytest.raises(ValueError, match=r"dof_pos must have shape \(2, 28\)"):
        world4.reset(torch.tensor([0, 1]), torch.zeros(2, 3), torch.zeros(2, 4), torch.zeros(2, 27))


@CUDA
def test_cuda_graph_matches_eager():
    worlds = [CharacterWorld(WorldConfig(capture_graph=g), num_envs=8, device="cuda:0") for g in (True, False)]
    assert worlds[0].graph is not None and worlds[1].graph is None
    gen = torch.Generator(device="cuda:0").manual_seed(0)
    targets = [0.3 * torch.randn(8, 28, generator=gen, device="cuda:0") for _ in range(30)]
    for w in worlds:
        w.reset(torch.arange(8, device="cuda:0"), *w.rest_pose(8))
        for t in targets:
            w.targets.copy_(t)
            w.step()
    torch.testing.assert_close(worlds[0].body_pos, worlds[1].body_pos, atol=1e-4, rtol=0)


def test_reset_where_equals_indexed_reset(world4):
    w = world4
    skel = w.skeleton
    rng = np.random.default_rng(5)
    dofs = torch.tensor(rng.uniform(0.3 * skel.dof_lower, 0.3 * skel.dof_upper, size=(4, skel.num_dofs)), dtype=torch.float32)
    pos = torch.tensor([[0.0, 0.0, 1.0], [1.0, 1.0, 1.1], [2.0, 0.0, 1.0], [0.5, -1.0, 0.95]])
    rot = torch.tensor(quat.normalize(rng.normal(size=(4, 4))), dtype=torch.float32)
    w.reset(torch.arange(4), *w.rest_pose(4))
    w.step()
    kept = w.body_pos[[0, 2]].clone()
    w.reset_where(torch.tensor([False, True, False, True]), pos, rot, dofs)
    assert torch.equal(w.body_pos[[0, 2]], kept)
    after_where = w.body_pos[[1, 3]].clone()
    w.reset(torch.tensor([1, 3]), pos[[1, 3]], rot[[1, 3]], dofs[[1, 3]])
    torch.testing.assert_close(w.body_pos[[1, 3]], after_where)


def test_hands_may_touch_per_world():
    """A hand on the ground ends the episode only in the worlds whose flag forbids it: two
    characters in the same cartwheel pose (hand down, nothing else but feet near the ground)."""
    from racon_warp.character import FOOT_BODIES, HAND_BODIES
    from racon_warp.motion import load_motion

    from .conftest import motion_file

    m = load_motion(motion_file("deepmimic/humanoid3d_cartwheel.txt")).resampled(30).ground_aligned()
    w = CharacterWorld(WorldConfig(), num_envs=2)
    names = w.skeleton.body_names
    hands = [names.index(b) for b in HAND_BODIES]
    others = [i for i, b in enumerate(names) if b not in HAND_BODIES + FOOT_BODIES]
    clear = m.body_pos[:, others, 2].min(axis=1) > 0.15
    frame = int(np.argmin(np.where(clear, m.body_pos[:, hands, 2].min(axis=1), np.inf)))
    assert m.body_pos[frame, hands, 2].min() < 0.1, "the clip should have a frame with a hand (wrist) near the ground"
    pose = lambda x: torch.tensor(np.repeat(x[frame : frame + 1], 2, axis=0), dtype=torch.float32)  # noqa: E731
    root = pose(m.root_pos)
    root[:, 2] -= m.body_pos[frame, hands, 2].min() - 0.005  # the hand just touches
    w.hands_allowed.copy_(torch.tensor([1, 0], dtype=torch.int32))
    w.reset(torch.arange(2), root, pose(m.root_rot), pose(m.dofs))
    w._update_termination()
    assert all(int(w.touch_mask[i]) & sum(1 << h for h in hands) for i in range(2)), "a hand should touch in both worlds"
    assert w.terminated.tolist() == [0, 1]
