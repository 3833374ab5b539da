"""ASE's two stages (ase-llc, ase) in the shared runner: every new RL mechanism on a
hand-computed case, the encoder's mutual-information reward learning, latents reaching the
controller, checkpoints (exact resume, init-from, play, eval, export) and the command line."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict

from racon_warp.learning.checkpoint import CheckpointError, load_checkpoint
from racon_warp.learning.configs import PPOConfig, TrainConfig, get_config
from racon_warp.learning.discriminator import DiscriminatorConfig, encoder_loss_of
from racon_warp.learning.policy import export_policies, load_policy
from racon_warp.learning.rewards import mutual_information_reward
from racon_warp.learning.skills import (
    DiversityLoss,
    SkillConfig,
    SkillLatents,
    sample_unit_latents,
    unit_latents,
)
from racon_warp.learning.trainer import Trainer
from racon_warp.motion import load_motion
from racon_warp.motion.database import MotionDatabase
from racon_warp.task.config import DatabaseConfig
from racon_warp.task.env import RaconEnv

from ..conftest import DEVICES, init_from, motion_file, resume_from, trainer_of

STEPS = 28
SMALL = PPOConfig(hidden_dims=(64, 64))
"""Small networks keep the CPU tests to seconds; the mechanisms do not depend on the widths."""
SMALL_DISC = DiscriminatorConfig(history=2, hidden_dims=(64, 64), batch_size=256)


def small(name: str, **changes) -> TrainConfig:
    cfg = get_config(name)
    retriever = PPOConfig(hidden_dims=SMALL.hidden_dims, init_std=cfg.retriever.init_std)
    return cfg.replace(
        steps_per_iteration=STEPS, controller=SMALL, retriever=retriever, discriminator=SMALL_DISC, **changes
    )


@pytest.fixture(scope="module")
def walk_db(tmp_path_factory):
    """One small locomotion database (two clips' worth of walking and running), and its file."""
    files = ("deepmimic/humanoid3d_walk.txt", "deepmimic/humanoid3d_run.txt")
    db = MotionDatabase.build("locomotion", [load_motion(motion_file(f)).resampled(30).ground_aligned() for f in files])
    path = db.save(tmp_path_factory.mktemp("ase") / "locomotion.npz")
    return {"locomotion": db}, str(path)


def runner_of(cfg: TrainConfig, dbs, num_envs: int = 8, seed: int = 0, out=None) -> Trainer:
    torch.manual_seed(seed)
    return trainer_of(cfg, RaconEnv(cfg.env, dbs, num_envs, seed=seed), out)


# -- the mechanisms, by hand ----------------------------------------------------------------------
def test_latents_are_scaled_onto_the_unit_sphere():
    got = unit_latents(torch.tensor([[3.0, 4.0], [0.0, -2.0], [0.0, 0.0]]))
    torch.testing.assert_close(
        got, torch.tensor([[0.6, 0.8], [0.0, -1.0], [0.0, 0.0]])
    )  # a zero vector stays zero, not NaN
    z = sample_unit_latents(20000, 3, "cpu", torch.Generator().manual_seed(0))
    torch.testing.assert_close(z.norm(dim=1), torch.ones(20000))
    # uniform on the sphere: every coordinate has mean 0 and variance 1/3
    assert float(z.mean(0).abs().max()) < 0.02 and float((z.var(0) - 1 / 3).abs().max()) < 0.01


def test_a_latent_is_held_for_its_drawn_steps_and_redrawn_at_episode_ends():
    """min = max = 3: each latent serves steps t..t+2 and changes exactly at 0, 3, 6, ...; an
    episode end after step 4 redraws at once and that latent serves steps 5, 6, 7."""
    latents = SkillLatents(2, SkillConfig(latent_dim=4, resample_min_steps=3, resample_max_steps=3), "cpu", seed=1)
    served = []
    for step in range(9):
        latents.tick()
        served.append(latents.z.clone())
        assert torch.allclose(latents.z.norm(dim=1), torch.ones(2))
        latents.redraw(torch.tensor([step == 4, False]))
    changed = [[not torch.equal(served[t][e], served[t - 1][e]) for t in range(1, 9)] for e in range(2)]
    # step:         1      2      3     4      5     6      7      8
    assert changed[0] == [False, False, True, False, True, False, False, True]
    assert changed[1] == [False, False, True, False, False, True, False, False]


def test_hold_times_cover_the_configured_range():
    latents = SkillLatents(64, SkillConfig(latent_dim=2, resample_min_steps=2, resample_max_steps=5), "cpu", seed=3)
    runs, length, previous = set(), torch.zeros(64, dtype=torch.long), None
    for _ in range(200):
        latents.tick()
        if previous is not None:
            changed = (latents.z != previous).any(1)
            runs.update(length[changed].tolist())
            length = torch.where(changed, 1, length + 1)
        else:
            length += 1
        previous = latents.z.clone()
    assert runs == {2, 3, 4, 5}


@pytest.mark.parametrize("device", DEVICES)
def test_mutual_information_reward_matches_the_formula(device):
    mu = torch.tensor([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.6, 0.8]], device=device)
    z = torch.tensor([[0.6, 0.8], [0.6, 0.8], [0.6, 0.8], [0.6, 0.8]], device=device)
    # kappa max(0, mu . z): 0.6, 0.8, clipped -0.6, 1.0 (the same direction)
    torch.testing.assert_close(mutual_information_reward(mu, z, kappa=2.0).cpu(), torch.tensor([1.2, 1.6, 0.0, 2.0]))
    gen = torch.Generator().manual_seed(0)
    mu, z = (unit_latents(torch.randn(4, 64, generator=gen)) for _ in range(2))
    torch.testing.assert_close(
        mutual_information_reward(mu.to(device), z.to(device), 0.5).cpu(), 0.5 * (mu * z).sum(1).clamp_min(0)
    )
    with pytest.raises(
        ValueError, match=r"mean_direction and latent must both be \(num_envs, D\), got \(3, 64\) and \(4, 64\)"
    ):
        mutual_information_reward(mu[:3], z, 1.0)


def test_controller_reward_adds_the_weighted_mutual_information():
    from racon_warp.learning.rewards import policy_rewards
    from racon_warp.task.rewards import RewardConfig

    r_mi = mutual_information_reward(
        torch.tensor([[1.0, 0.0], [0.0, 1.0]]), torch.tensor([[1.0, 0.0], [1.0, 0.0]]), kappa=1.0
    )
    zero = torch.zeros(2)
    paid = policy_rewards({"r_g": zero, "r_ref": zero, "r_g_retr": zero}, {"r_prior": torch.tensor([1.0, 0.4]), "r_mi": r_mi},
                          RewardConfig(w_g=0.0, w_ref=0.0, w_prior=0.5, w_mi=0.25), torch.zeros(2, dtype=torch.bool))  # fmt: skip
    torch.testing.assert_close(paid.controller, torch.tensor([0.5 + 0.25, 0.2]))


def test_diversity_ratio_and_loss_by_hand():
    """Opposite unit actions for orthogonal latents: action change mean((1, -1)^2) = 1 over a
    latent distance (1 - 0) / 2 = 0.5, a ratio of ~2; actions beyond [-1, 1] count clipped."""
    mean, other = torch.tensor([[3.0, 0.0]]), torch.tensor([[0.0, 1.0]])
    z, other_z = torch.tensor([[1.0, 0.0]]), torch.tensor([[0.0, 1.0]])
    ratio = DiversityLoss.ratio(mean, other, z, other_z)
    torch.testing.assert_close(ratio, torch.tensor([1.0 / (0.5 + DiversityLoss.EPS)]))

    class TwiceTheLatent(torch.nn.Module):  # mu(s, z) = 2 z + s: the actor the loss calls for z'
        def forward(self, obs):
            x = obs["policy"]
            return 2 * x[:, 2:] + x[:, :2]

    obs = TensorDict({"policy": torch.tensor([[0.1, -0.2, 0.6, 0.8], [0.0, 0.3, -1.0, 0.0]])}, batch_size=[2])
    actor = TwiceTheLatent()
    mean = actor(obs).requires_grad_(True)
    loss = DiversityLoss(latent_dim=2, weight=0.01, target=1.0)
    torch.manual_seed(4)
    got = loss(actor, obs, mean)
    torch.manual_seed(4)  # the same fresh latents, drawn here in plain torch
    other_z = torch.randn(2, 2)
    other_z = other_z / other_z.norm(dim=1, keepdim=True)
    other_mean = 2 * other_z + obs["policy"][:, :2]
    z = obs["policy"][:, 2:]
    action_change = ((mean.clamp(-1, 1) - other_mean.clamp(-1, 1)) ** 2).mean(1)
    want = 0.01 * ((1.0 - action_change / ((1 - (z * other_z).sum(1)) / 2 + 1e-5)) ** 2).mean()
    torch.testing.assert_close(got, want)
    got.backward()
    assert mean.grad is not None and bool(mean.grad.abs().sum() > 0)  # the actions' gradient flows


def test_encoder_loss_is_the_negative_mean_cosine():
    mu = torch.tensor([[1.0, 0.0], [0.0, 1.0]])
    z = torch.tensor([[0.6, 0.8], [0.6, 0.8]])
    torch.testing.assert_close(encoder_loss_of(mu, z), torch.tensor(-(0.6 + 0.8) / 2))


def test_config_validation_names_the_field():
    with pytest.raises(
        ValueError, match=r"SkillConfig.latent_dim must be in \[2, 1024\] values \(MAX_ACTION_DIM\), got 1"
    ):
        SkillConfig(latent_dim=1)
    with pytest.raises(ValueError, match="1 <= min <= max, got 5, 2"):
        SkillConfig(resample_min_steps=5, resample_max_steps=2)
    with pytest.raises(ValueError, match="set learn_controller false"):
        get_config("ase").replace(learn_controller=True)
    with pytest.raises(ValueError, match="nothing would learn"):
        get_config("ase").replace(learn_retriever=False)
    with pytest.raises(ValueError, match="TrainConfig.skills needs a discriminator: the skill encoder is a head of it"):
        get_config("ase-llc").replace(discriminator=None)
    with pytest.raises(ValueError, match="set env.use_retrieval false"):
        get_config("ase-llc").with_env(use_retrieval=True).replace(discriminator=DiscriminatorConfig(history=3))


# -- the encoder learns the latents from transitions ---------------------------------------------
@pytest.mark.slow
def test_encoder_mutual_information_rises_on_transitions_of_a_fixed_policy(walk_db):
    """A fixed policy, a = W z (PD targets that depend on the latent only), rolls out under
    fixed latents (each environment holds one until its episode ends); the discriminator and its
    encoder then train on those transitions only. The mutual-information reward
    kappa max(0, mu . z) on held-out transitions starts near 0 (a random encoder) and must rise
    well above it: a wrong sign or a missing gradient in the encoder's loss leaves it at 0."""
    dbs, _ = walk_db
    skills = SkillConfig(resample_min_steps=10_000, resample_max_steps=10_000)
    disc_cfg = DiscriminatorConfig(history=2, hidden_dims=(64, 64), batch_size=256, learning_rate=1e-3)
    cfg = small("ase-llc", skills=skills).replace(discriminator=disc_cfg).with_env(randomize_episode_start=False)
    runner = runner_of(cfg, dbs, num_envs=16)
    disc, trainer, controller = runner.discriminator, runner.disc_trainer, runner.controller
    mixing = torch.randn(64, runner.env.num_actions, generator=torch.Generator().manual_seed(0)) / 4
    act = controller.act

    def fixed_policy(obs):
        act(obs)  # rsl-rl's transition bookkeeping; the actions taken are W z
        return obs["policy"][:, -64:] @ mixing

    controller.act = fixed_policy

    def rows():
        controller.storage.clear()
        return runner.rollout()["samples"]

    train, held_out = torch.cat([rows(), rows()]), rows()

    def mutual_information(x):
        with torch.no_grad():
            _, mu = disc.logits_and_latents(x[:, : disc.input_dim])
        return float((mu * x[:, disc.input_dim :]).sum(1).clamp_min(0).mean())

    before = mutual_information(held_out)
    stats = trainer.update(train, steps=150)
    after = mutual_information(held_out)
    assert before < 0.1 and after > before + 0.2, (before, after)
    assert stats["disc/encoder_loss"] < -0.5  # on its training transitions


# -- the two stages in the runner -----------------------------------------------------------------
@pytest.fixture(scope="module")
def llc_checkpoint(walk_db, tmp_path_factory):
    dbs, path = walk_db
    cfg = small("ase-llc").with_env(databases=DatabaseConfig(names=(path,)))
    runner = runner_of(cfg, dbs)
    for _ in range(2):
        stats = runner.run_iteration()
    return runner, stats, runner.checkpoints.save(tmp_path_factory.mktemp("llc") / "model_2.pt", optimizers=False)


@pytest.mark.slow
def test_pretraining_trains_two_iterations_with_finite_losses(llc_checkpoint):
    runner, stats, _ = llc_checkpoint
    assert all(math.isfinite(v) for v in stats.values())
    for key in (
        "controller/surrogate",
        "controller/diversity",
        "disc/loss",
        "disc/encoder_loss",
        "reward/r_mi",
        "reward/r_prior",
    ):
        assert key in stats, key
    assert stats["controller/diversity"] > 0
    assert runner.retriever is None and runner.discriminator.latent_dim == 64
    # the controller reads its state (84) and the latent (64), no goal
    assert runner.controller_obs()["policy"].shape == (8, 84 + 64)
    torch.testing.assert_close(runner.controller_obs()["policy"][:, 84:], runner.latents.z)


@pytest.mark.slow
def test_steering_trains_two_iterations_over_the_frozen_controller(walk_db, llc_checkpoint):
    dbs, _ = walk_db
    _, _, path = llc_checkpoint
    cfg = small("ase")
    runner = runner_of(cfg, dbs, seed=2)
    assert init_from(runner, path) == ["controller", "discriminator"]
    frozen = [
        p.clone() for m in (runner.controller.get_policy(), runner.discriminator) for p in m.state_dict().values()
    ]
    for _ in range(2):
        stats = runner.run_iteration()
    assert all(math.isfinite(v) for v in stats.values())
    assert "retriever/surrogate" in stats and not any(k.startswith(("controller/", "disc/")) for k in stats)
    now = [p for m in (runner.controller.get_policy(), runner.discriminator) for p in m.state_dict().values()]
    assert all(torch.equal(a, b) for a, b in zip(frozen, now, strict=True))  # neither learned
    assert runner.disc_trainer is None


@pytest.mark.slow
def test_steering_latents_reach_the_controller_normalised(walk_db):
    """In the rollout and in play, the controller's last 64 inputs are the steering policy's
    latest actions scaled to unit length, from each decision to the next (14 steps)."""
    dbs, _ = walk_db
    runner = runner_of(small("ase"), dbs, num_envs=4)
    steer, ctrl = runner.retriever, runner.controller
    decided, seen = [], []
    act, policy = steer.act, ctrl.get_policy()

    def steering(obs):
        decided.append(act(obs).clone())
        return decided[-1]

    def frozen_controller(obs):
        seen.append(obs["policy"][:, -64:].clone())
        return policy(obs)

    steer.act, ctrl.get_policy = steering, lambda: frozen_controller
    runner.rollout()
    assert len(decided) == STEPS // runner.env.interval and len(seen) == STEPS
    for t, latent in enumerate(seen):
        want = decided[t // runner.env.interval]
        torch.testing.assert_close(latent, want / want.norm(dim=1, keepdim=True))
    seen.clear()
    from racon_warp.learning.player import Player

    learners = runner.learners
    learners.retriever_actor, learners.controller_actor = (lambda obs: torch.full((4, 64), 3.0)), frozen_controller
    Player(learners, runner.env).play_step()
    torch.testing.assert_close(seen[0], torch.full((4, 64), 1 / 8))  # (3, ..., 3) / (3 * 8)


@pytest.mark.slow
def test_a_steering_run_refuses_a_controller_without_latents(walk_db, tmp_path):
    dbs, _ = walk_db
    amp = trainer_of(get_config("amp"), RaconEnv(get_config("amp").env, dbs, 2), None).checkpoints.save(
        tmp_path / "amp.pt", optimizers=False
    )
    runner = runner_of(small("ase"), dbs, num_envs=2)
    with pytest.raises(
        CheckpointError, match="config 'amp' has no skill latents; 'ase' needs a controller of 64-d latents"
    ):
        init_from(runner, amp)
    other = small("ase-llc").with_env(action_scale=0.3)
    llc = runner_of(other, dbs, num_envs=2).checkpoints.save(tmp_path / "llc.pt", optimizers=False)
    with pytest.raises(
        CheckpointError, match=r"its controller was trained with env.action_scale = 0.3, this run has 0.5"
    ):
        init_from(runner, llc)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["ase-llc", "ase"])
def test_split_run_with_resume_equals_one_run(name, walk_db, llc_checkpoint, tmp_path):
    """1 + resume + 1 iterations equal 2 in one run, bit for bit on CPU: the full checkpoint
    holds the latents and their generator besides everything else."""
    dbs, _ = walk_db
    cfg = small(name).replace(steps_per_iteration=14)
    _, _, llc = llc_checkpoint

    def runner(seed=0):
        r = runner_of(cfg, dbs, num_envs=4, seed=seed)
        if name == "ase":
            init_from(r, llc)
        return r

    def parameters(r):
        nets = [r.controller.get_policy(), r.discriminator] + (
            [r.retriever.get_policy()] if r.retriever is not None else []
        )
        return [p.detach() for m in nets for p in m.parameters()]

    whole = runner()
    whole.run_iteration(), whole.run_iteration()
    first = runner()
    first.run_iteration()
    path = first.checkpoints.save(tmp_path / "model_1.pt")
    assert "latents" in load_checkpoint(path)
    second = runner(seed=5)
    resume_from(second, path)
    second.run_iteration()
    assert second.iteration == whole.iteration == 2
    torch.testing.assert_close(second.latents.z, whole.latents.z, rtol=0, atol=0)
    for a, b in zip(parameters(whole), parameters(second), strict=True):
        assert torch.equal(a, b)


@pytest.mark.slow
def test_a_resume_checks_the_latents_before_loading(walk_db, tmp_path):
    from racon_warp.learning.checkpoint import save_checkpoint

    dbs, _ = walk_db
    runner = runner_of(small("ase-llc"), dbs, num_envs=4)
    state = runner.checkpoints.state()
    state["latents"]["z"] = torch.zeros(3, 64)
    path = save_checkpoint(state, tmp_path / "model_0.pt")
    with pytest.raises(
        CheckpointError, match=r"key 'latents.z' must be \(4, 64\) torch.float32 for this run, got \(3, 64\)"
    ):
        resume_from(runner_of(small("ase-llc"), dbs, num_envs=4), path)


# -- the command line: train both stages, then eval, play and export the steering checkpoint ------
@pytest.mark.slow
def test_both_stages_on_the_command_line(walk_db, tmp_path, capsys):
    import json

    from racon_warp.cli import main

    _, db = walk_db
    small_nets = [
        "--set",
        "controller.hidden_dims=[64,64]",
        "--set",
        "retriever.hidden_dims=[64,64]",
        "--set",
        "discriminator.hidden_dims=[64,64]",
    ]
    common = [
        "--num-envs",
        "4",
        "--iterations",
        "1",
        "--databases",
        db,
        "--steps-per-iteration",
        "14",
        "--quiet",
        *small_nets,
    ]
    assert main(["train", "--config", "ase-llc", "--out", str(tmp_path / "llc"), *common]) == 0
    assert main(["train", "--config", "ase", "--out", str(tmp_path / "ase"), *common]) == 2
    assert (
        "racon: error: config 'ase' keeps its controller frozen: pass --init-from the checkpoint of an ase-llc run"
        in capsys.readouterr().err
    )
    assert (
        main(
            ["train", "--config", "ase", "--init-from", str(tmp_path / "llc"), "--out", str(tmp_path / "ase"), *common]
        )
        == 0
    )
    ckpt = str(tmp_path / "ase" / "model_last.pt")
    stored = load_checkpoint(ckpt)
    assert (
        stored["config"]["name"] == "ase"
        and stored["obs_dims"]["controller"] == 84 + 64
        and stored["action_dims"]["retriever"] == 64
    )
    capsys.readouterr()
    # the steering checkpoint alone evaluates, plays and exports: the controller travels inside it
    assert main(["eval", ckpt, "--db", db, "--num-envs", "2", "--seconds", "1", "--json", "--quiet"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["checkpoints"][0]["config"] == "ase" and math.isfinite(
        report["checkpoints"][0]["metrics"]["overall"]["mve"]
    )
    script = tmp_path / "script.json"
    script.write_text(json.dumps({"commands": [{"t": 0.0, "direction_deg": 90, "speed": 1.0}], "duration_s": 1.0}))
    assert main(["play", ckpt, "--headless", "--script", str(script), "--db", db, "--quiet"]) == 0
    assert (
        main(
            ["export", "usd", ckpt, "--script", str(script), "--db", db, "--out", str(tmp_path / "ase.usda"), "--quiet"]
        )
        == 0
    )
    written = export_policies(load_policy(ckpt), tmp_path / "policies")
    assert sorted(p.name for p in written) == ["controller.onnx", "controller.pt", "steering.onnx", "steering.pt"]
    controller, steering = (torch.jit.load(str(tmp_path / "policies" / f"{n}.pt")) for n in ("controller", "steering"))
    assert controller(torch.zeros(3, 84 + 64)).shape == (3, 28) and steering(
        torch.zeros(3, stored["obs_dims"]["retriever"])
    ).shape == (3, 64)
