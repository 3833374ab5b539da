"""Features through the simulated-character path equal features computed from the clip."""

import numpy as np
import pytest
import torch

from racon_warp.motion import load_motion
from racon_warp.motion.database import MotionDatabase
from racon_warp.retrieval import ReferenceClips
from racon_warp.retrieval.table import database_frames
from racon_warp.sim import CharacterWorld, WorldConfig
from racon_warp.task.features import StateFeatures

from ..conftest import DEVICES, motion_file
from ..reference import goal_reference_obs


def test_sim_path_equals_clip_path():
    walk = load_motion(motion_file("deepmimic/humanoid3d_run.txt")).resampled(30).ground_aligned()
    db = MotionDatabase.build("run", [walk])
    n = 6
    frames = np.linspace(0, db.num_frames - 1, n).astype(int)
    demo = {k: v[frames] for k, v in database_frames(db, "cpu").items()}
    world = CharacterWorld(WorldConfig(), num_envs=n)
    world.reset(
        torch.arange(n),
        demo["root_pos"],
        demo["root_rot"],
        demo["dofs"],
        demo["root_lin_vel"],
        demo["root_ang_vel"],
        demo["dof_vel"],
    )
    sim = StateFeatures(n).from_world(world).clone()
    direct = StateFeatures(n).from_frames(demo).clone()
    torch.testing.assert_close(sim, direct, atol=1e-4, rtol=0)


def test_reference_path_equals_clip_path():
    walk = load_motion(motion_file("deepmimic/humanoid3d_walk.txt")).resampled(30).ground_aligned()
    db = MotionDatabase.build("walk", [walk])
    n = 4
    env = ReferenceClips({"walk": db}, n)
    # characters standing exactly where the clips start: stitching is then the identity
    clips = np.array([0, 3, 7, 11])
    start = db.clip_start[clips]
    root_pos = torch.tensor(db.root_pos[start])
    root_rot = torch.tensor(db.root_rot[start])
    env.retrieve(
        torch.tensor(db.keys[clips]), torch.ones(n, db.key_dim), torch.ones(n, dtype=torch.int32), root_pos, root_rot
    )
    assert np.array_equal(env.clip.numpy(), clips)
    feats = StateFeatures(n)
    for offset in (1, 2):
        demo = {k: v[start + offset] for k, v in database_frames(db, "cpu").items()}
        want = StateFeatures(n).from_frames(demo).clone()
        torch.testing.assert_close(feats.from_reference(env, offset).clone(), want, atol=1e-4, rtol=0)


@pytest.mark.parametrize("device", DEVICES)
def test_goal_and_reference_kernel_equals_torch_reference(device):
    import warp as wp

    from racon_warp.task import kernels as env_kernels

    g = torch.Generator().manual_seed(7)
    n = 257
    rnd = lambda *shape: torch.randn(*shape, generator=g)  # noqa: E731
    unit = lambda x: x / x.norm(dim=-1, keepdim=True)  # noqa: E731
    pos, ref_pos = rnd(n, 3), rnd(n, 3)
    rot, ref_rot = unit(rnd(n, 4)), unit(rnd(n, 4))
    direction, speed = unit(rnd(n, 2)), rnd(n).abs() * 3
    phase = torch.randint(0, 14, (n,), generator=g, dtype=torch.int32)
    inputs = [t.to(device) for t in (pos, rot, direction, speed, ref_pos, ref_rot, phase)]
    goal = wp.zeros((n, 3), dtype=float, device=device)
    reference = wp.zeros((n, 6), dtype=float, device=device)
    dtypes = (wp.vec3, wp.quat, wp.vec2, wp.float32, wp.vec3, wp.quat, wp.int32)
    wp.launch(
        env_kernels.goal_reference_obs_kernel, dim=n,
        inputs=[*(wp.from_torch(t, dtype=d) for t, d in zip(inputs, dtypes)), 14.0], outputs=[goal, reference], device=device,
    )  # fmt: skip
    want_goal, want_reference = goal_reference_obs(pos, rot, direction, speed, ref_pos, ref_rot, phase, 14.0)
    torch.testing.assert_close(wp.to_torch(goal).cpu(), want_goal, atol=2e-5, rtol=1e-5)
    torch.testing.assert_close(wp.to_torch(reference).cpu(), want_reference, atol=2e-5, rtol=1e-5)
