"""Reward and feature kernels against their torch references; perfect tracking gives 1."""

import numpy as np
import pytest
import torch

from racon_warp import quat
from racon_warp.character import load_skeleton
from racon_warp.learning.rewards import prior_reward
from racon_warp.task.features import FeatureLayout, StateFeatures
from racon_warp.task.rewards import RewardConfig, Rewards

from .. import reference as ref
from ..conftest import DEVICES

REL = 1e-5


def random_state(n, rng, dev):
    skel = load_skeleton()
    t = lambda x: torch.tensor(np.asarray(x), dtype=torch.float32, device=dev)  # noqa: E731
    return dict(
        root_pos=t(rng.normal(size=(n, 3))),
        root_rot=t(quat.normalize(rng.normal(size=(n, 4)))),
        root_lin_vel=t(rng.normal(size=(n, 3))),
        root_ang_vel=t(rng.normal(size=(n, 3))),
        dofs=t(rng.normal(size=(n, skel.num_dofs))),
        dof_vel=t(rng.normal(size=(n, skel.num_dofs))),
        body_pos=t(rng.normal(size=(n, skel.num_bodies, 3))),
    )


def close(a, b):
    torch.testing.assert_close(a.cpu(), b.cpu(), rtol=REL, atol=REL)


@pytest.mark.parametrize("device", DEVICES)
def test_state_features_match_torch(device):
    rng = np.random.default_rng(0)
    s = random_state(33, rng, device)
    feats = StateFeatures(33, device)
    key = torch.as_tensor(load_skeleton().key_body_ids, dtype=torch.long)
    got = feats._launch(*s.values())
    want = ref.state_features(*[v.cpu().double() for v in s.values()], key)
    assert got.shape == (33, feats.layout.dim)
    close(got, want.float())


@pytest.mark.parametrize("device", DEVICES)
def test_reward_kernels_match_torch(device):
    rng = np.random.default_rng(1)
    n = 40
    a, b = random_state(n, rng, device), random_state(n, rng, device)
    r = Rewards(n, device=device)
    key = torch.as_tensor(load_skeleton().key_body_ids, dtype=torch.long)
    args = [
        a["root_pos"],
        a["root_rot"],
        a["root_ang_vel"],
        a["body_pos"],
        a["dofs"],
        b["root_pos"],
        b["root_rot"],
        b["root_ang_vel"],
        b["body_pos"],
        b["dofs"],
    ]
    cfg = RewardConfig(w_loc=0.3, w_pose=0.2, k_pose=0.01)
    r = Rewards(n, cfg, device=device)
    r.reference(*args)
    want = ref.reference_reward(*[x.cpu().double() for x in args], key, r.config)
    for name, w in zip(("r_h", "r_rrot", "r_ravel", "r_loc", "r_pose", "r_ref"), want):
        close(r.terms[name], w.float())
    direction = torch.nn.functional.normalize(torch.randn(n, 2, device=device), dim=1)
    speed = torch.rand(n, device=device) * 3
    speed[:5] = 0.0
    close(
        r.goal(a["root_lin_vel"], direction, speed),
        ref.goal_reward(a["root_lin_vel"].cpu().double(), direction.cpu().double(), speed.cpu().double()).float(),
    )
    logits = torch.randn(n, device=device) * 4
    for loss in ("bce", "lsq"):
        close(prior_reward(logits, loss, r.config), ref.prior_reward(logits.cpu().double(), loss=loss).float())
    # the least-squares prior is bounded: 1 at d = 1 (looks real), 0 from d <= -1 on (looks fake)
    close(
        prior_reward(torch.tensor([1.0, -1.0, -5.0, 3.0], device=device), "lsq", RewardConfig()),
        torch.tensor([1.0, 0.0, 0.0, 0.0], device=device),
    )


@pytest.mark.parametrize("device", DEVICES)
def test_perfect_tracking_gives_one(device):
    rng = np.random.default_rng(2)
    n = 16
    a = random_state(n, rng, device)
    r = Rewards(n, RewardConfig(w_loc=0.3, w_pose=0.2), device=device)
    r.reference(
        a["root_pos"],
        a["root_rot"],
        a["root_ang_vel"],
        a["body_pos"],
        a["dofs"],
        a["root_pos"],
        a["root_rot"],
        a["root_ang_vel"],
        a["body_pos"],
        a["dofs"],
    )
    close(r.terms["r_ref"], torch.ones(n))
    # the same tilt under another heading is still perfect: r_rrot is yaw-independent
    turned = torch.tensor(
        quat.mul(quat.from_yaw(np.full(n, 1.3)), a["root_rot"].cpu().numpy().astype(np.float64)),
        dtype=torch.float32,
        device=device,
    )
    r.reference(
        a["root_pos"],
        a["root_rot"],
        a["root_ang_vel"],
        a["body_pos"],
        a["dofs"],
        a["root_pos"],
        turned,
        a["root_ang_vel"],
        a["body_pos"],
        a["dofs"],
    )
    close(r.terms["r_rrot"], torch.ones(n))
    v = torch.zeros(n, 3, device=device)
    direction = torch.nn.functional.normalize(torch.randn(n, 2, device=device), dim=1)
    v[:, :2] = 1.7 * direction
    close(r.goal(v, direction, torch.full((n,), 1.7, device=device)), torch.ones(n))


def test_reward_config_is_validated():
    with pytest.raises(ValueError, match="sum to 1"):
        RewardConfig(w_loc=0.9)
    with pytest.raises(ValueError, match="k_h must be > 0"):
        RewardConfig(k_h=0.0)


def test_layout_mismatch_names_both():
    ours = FeatureLayout.for_skeleton()
    other = FeatureLayout(ours.names[:-3], ours.skeleton)
    with pytest.raises(ValueError, match=r"database has 81 features .* character config has 84 features"):
        ours.check_compatible(other)


def test_policies_are_paid_the_weighted_task_and_learned_terms_and_nothing_on_a_fault():
    """The learner's sums (learning/rewards.py), by hand: controller w_g r_g + w_ref r_ref + w_prior
    r_prior, retriever w~_g r~_g + w_prior r_prior; a faulted step pays neither policy."""
    from racon_warp.learning.rewards import policy_rewards

    task = {
        "r_g": torch.tensor([1.0, 0.0, 1.0]),
        "r_ref": torch.tensor([0.5, 0.5, 0.5]),
        "r_g_retr": torch.tensor([0.25, 0.5, 1.0]),
    }
    learned = {"r_prior": torch.tensor([1.0, 0.0, 0.5]), "r_mi": torch.tensor([9.0, 9.0, 9.0])}  # r_mi weighs 0 here
    paid = policy_rewards(
        task, learned, RewardConfig(w_g=0.5, w_ref=0.5, w_prior=0.5, w_g_retr=1.0), torch.tensor([False, False, True])
    )
    assert paid.controller.tolist() == [1.25, 0.25, 0.0]
    assert paid.retriever.tolist() == [0.75, 0.5, 0.0]
