"""The optimised update path (racon_warp.learning.speed) learns what the baseline learns, with a
bounded number of host syncs per update."""

import copy
import logging

import pytest
import torch
from rsl_rl.modules import EmpiricalNormalization

from racon_warp.learning.configs import get_config
from racon_warp.learning.speed import DeviceCountNormalization, HostSyncCounter, SpeedConfig
from racon_warp.learning.trainer import Trainer
from racon_warp.task.env import RaconEnv

from ..conftest import CUDA, DEVICES, resume_from, trainer_of
from ..learning.test_training import STEPS, databases, db_files  # noqa: F401  (db_files is a fixture)

LOSS_RTOL = 1e-6
"""On CPU the optimised path runs the baseline's arithmetic in the same order (the step size in
float64 on the device): the losses agree to rounding, in practice exactly."""


def _runner(paths, speed: SpeedConfig, device: str = "cpu", num_envs: int = 8) -> Trainer:
    torch.manual_seed(0)  # network initialisation and rsl-rl's sampling and mini-batch shuffles
    cfg = get_config("racon").replace(steps_per_iteration=STEPS)
    env = RaconEnv(cfg.env, databases(paths), num_envs, device, seed=0)
    return trainer_of(cfg, env, None, device=str(env.torch_device), speed=speed)


def _learned(stats: dict) -> dict:
    return {k: v for k, v in stats.items() if k.split("/")[0] in ("controller", "retriever", "disc", "learning_rate")}


@pytest.mark.slow
def test_optimised_updates_learn_what_the_baseline_learns(db_files):  # noqa: F811
    """Two seeded iterations of the racon config: every loss, discriminator statistic and step
    size of the sync-free path matches rsl-rl's PPO path, and so do the trained weights."""
    runs = {}
    for name, speed in (("baseline", SpeedConfig.baseline()), ("optimised", SpeedConfig())):
        runner = _runner(db_files, speed)
        runs[name] = ([_learned(runner.run_iteration()) for _ in range(2)], runner)
    (base, rb), (fast, rf) = runs["baseline"], runs["optimised"]
    for it, (b, f) in enumerate(zip(base, fast)):
        assert b.keys() == f.keys()
        for k in b:
            assert f[k] == pytest.approx(b[k], rel=LOSS_RTOL, abs=1e-12), f"iteration {it + 1}: {k}"
    for pb, pf in zip(rb.controller.get_policy().parameters(), rf.controller.get_policy().parameters()):
        torch.testing.assert_close(pf, pb, rtol=LOSS_RTOL, atol=1e-9)


@pytest.mark.slow
def test_ppo_update_reads_the_host_once(db_files):  # noqa: F811
    """One sync-free PPO update (5 epochs x 4 mini-batches) reads the device once (its losses),
    the discriminator's once (its statistics); rsl-rl's PPO reads four values per mini-batch."""
    runner = _runner(db_files, SpeedConfig())
    rollout = runner.rollout()
    counts = {}
    for name, fn in (
        ("controller", runner.update_controller),
        ("retriever", runner.update_retriever),
        ("disc", lambda: runner.update_discriminator(rollout["samples"])),
    ):
        with HostSyncCounter() as c:
            fn()
        counts[name] = c.by_name
    assert counts == {"controller": {"tolist": 1}, "retriever": {"tolist": 1}, "disc": {"tolist": 1}}
    base = _runner(db_files, SpeedConfig.baseline())
    base.rollout()
    with HostSyncCounter() as c:
        base.update_controller()
    mini_batches = base.controller.num_learning_epochs * base.controller.num_mini_batches
    assert c.count >= 4 * mini_batches  # the counter sees rsl-rl's per-mini-batch reads


@pytest.mark.slow
def test_learning_rate_schedule_and_checkpoint_round_trip(db_files, tmp_path):  # noqa: F811
    """The device step size is what ``learning_rate`` reports, survives a checkpoint into a
    baseline runner as a float, and a rollback's back-off reaches the optimiser."""
    runner = _runner(db_files, SpeedConfig())
    runner.run_iteration()
    lr = runner.controller.learning_rate
    assert isinstance(runner.controller.optimizer.param_groups[0]["lr"], torch.Tensor)
    path = runner.checkpoints.save(tmp_path / "model.pt")
    base = _runner(db_files, SpeedConfig.baseline())
    resume_from(base, path)
    assert base.controller.learning_rate == lr and base.controller.optimizer.param_groups[0]["lr"] == lr
    again = _runner(db_files, SpeedConfig())
    resume_from(again, path)
    group = again.controller.optimizer.param_groups[0]
    assert isinstance(group["lr"], torch.Tensor) and float(group["lr"]) == again.controller.learning_rate == lr
    again.checkpoints.roll_back(again.checkpoints.rollback_point(), "test")
    assert float(again.controller.optimizer.param_groups[0]["lr"]) == pytest.approx(lr * 0.5)


@pytest.mark.slow
def test_rollback_point_survives_training_and_back_offs_compound(db_files):  # noqa: F811
    """A rollback loads a copy of the rollback point: training after it leaves the point as it
    was (loading the point itself made the optimisers' moments its tensors, so training wrote
    into it), and a second rollback to the same point halves the step sizes again."""
    runner = _runner(db_files, SpeedConfig())
    runner.run_iteration()
    good = runner.checkpoints.rollback_point()
    before = copy.deepcopy(good)
    disc_lr = float(runner.disc_trainer.optimizer.param_groups[0]["lr"])
    runner.checkpoints.roll_back(good, "test")
    runner.run_iteration()
    for key, state in good["disc_optimizer"]["state"].items():
        for field, value in state.items():
            assert torch.equal(value, before["disc_optimizer"]["state"][key][field]), (
                f"training changed the rollback point's {field}"
            )
    exp_avg = good["controller"]["optimizer_state_dict"]["state"][0]["exp_avg"]
    assert torch.equal(exp_avg, before["controller"]["optimizer_state_dict"]["state"][0]["exp_avg"])
    in_force = runner.controller.learning_rate
    runner.checkpoints.roll_back(good, "test")
    assert float(runner.disc_trainer.optimizer.param_groups[0]["lr"]) == pytest.approx(disc_lr * 0.25)
    assert runner.controller.learning_rate == pytest.approx(in_force * 0.5)


@pytest.mark.parametrize("device", DEVICES)
def test_device_count_normalization_matches_rsl_rl(device):
    """The discriminator's normaliser updates its statistics as rsl-rl's does, bit for bit."""
    g = torch.Generator().manual_seed(0)
    ours, theirs = DeviceCountNormalization(5).to(device), EmpiricalNormalization(5).to(device)
    for n in (7, 300, 1):
        x = (torch.randn(n, 5, generator=g) * 3 + 1).to(device)
        ours.update(x)
        theirs.update(x)
    for k, v in theirs.state_dict().items():
        torch.testing.assert_close(ours.state_dict()[k], v, rtol=0, atol=0)


@pytest.mark.slow
@CUDA
def test_optimised_updates_make_no_syncs_on_cuda(db_files, caplog):  # noqa: F811
    """On CUDA torch's sync debug mode sees, once the update graphs are captured, one sync per
    PPO update (the losses' read) and one per discriminator update (its statistics), none per
    mini-batch or step (rsl-rl's path: 144 and 140 per PPO update on an H100,
    `kernels/bench_learner.py`; 3 per PPO update on an H100 before the actor's and critic's
    normalisers made their batch count on the device: docs/benchmarks.md), and no captured graph is dropped
    and captured again. The first iteration's updates are not counted: they capture the graphs
    (a capture synchronises the device). Only the sync checker's per-sync warnings count
    (``speed.count_syncs``): enabling the checker also warns, once per process, that it "does not
    yet detect all synchronizing operations", which an H100 run traced (torch 2.11,
    torch/cuda/__init__.py:1270) after it had been taken for a graph recapture."""
    from racon_warp.learning.speed import count_syncs, update_precision

    runner = _runner(db_files, SpeedConfig(), "cuda:0", 64)
    with caplog.at_level(logging.INFO, logger="racon_warp.learning.graphs"):
        runner.update(runner.rollout())
        rollout = runner.rollout()
        bounds = (
            (runner.update_controller, 1),
            (runner.update_retriever, 1),
            (lambda: runner.update_discriminator(rollout["samples"]), 1),
        )
        for fn, bound in bounds:
            # the precision the graphs were captured with (a different one would recapture them)
            with update_precision(runner.device, runner.speed), count_syncs(runner.device) as syncs:
                fn()
            assert syncs["count"] <= bound, syncs["sites"]
    assert [r.getMessage() for r in caplog.records] == [], "a captured graph was dropped"


@pytest.mark.parametrize("device", DEVICES)
def test_count_syncs_counts_one_host_read(device):
    """The sync counter behind the no-sync bounds sees a host read: one ``.item()`` counts 1
    (on CUDA through torch's sync checker, whose warning text it matches; were that text to
    change, every bound would hold with a count of 0), and device-only work counts 0."""
    from racon_warp.learning.speed import count_syncs

    x = torch.ones(8, device=device)
    with count_syncs(torch.device(device)) as syncs:
        (x * 2).sum()
    assert syncs["count"] == 0
    with count_syncs(torch.device(device)) as syncs:
        (x * 2).sum().item()
    assert syncs["count"] == 1


def test_optimizer_state_load_restores_a_float_step_size():
    # a checkpoint's step size (e.g. the discriminator's after a rollback's back-off) comes back
    # on resumption; only a tensor step size keeps its object (filled with the saved value)
    from racon_warp.learning.speed import load_optimizer_state, make_adam

    w = torch.nn.Parameter(torch.ones(3))
    saved = make_adam([w], 2.5e-5, "cpu", SpeedConfig())
    saved.param_groups[0]["lr"] *= 0.5
    fresh = make_adam([w], 2.5e-5, "cpu", SpeedConfig())
    load_optimizer_state(fresh, saved.state_dict())
    assert fresh.param_groups[0]["lr"] == 1.25e-5
    lr = torch.tensor(2.5e-5, dtype=torch.float64)
    with_tensor = make_adam([w], lr, "cpu", SpeedConfig())
    load_optimizer_state(with_tensor, saved.state_dict())
    assert with_tensor.param_groups[0]["lr"] is lr and float(lr) == 1.25e-5


@pytest.mark.parametrize("device", DEVICES)
def test_sync_free_gaussian_samples_what_rsl_rl_samples(device):
    """The rollout's action draw without torch.normal's device read gives the same actions from
    the same random stream (so training is unchanged), and on CUDA reads nothing back."""
    from rsl_rl.modules.distribution import GaussianDistribution

    from racon_warp.learning.ppo import SyncFreeGaussian

    ours, theirs = (
        SyncFreeGaussian(6, init_std=0.7, std_type="log").to(device),
        GaussianDistribution(6, init_std=0.7, std_type="log").to(device),
    )
    with torch.no_grad():
        for d in (ours, theirs):
            d.log_std_param.copy_(torch.linspace(-1.0, 0.5, 6))
    mean = torch.randn(513, 6, generator=torch.Generator().manual_seed(0)).to(device)
    ours.update(mean)
    theirs.update(mean)
    torch.manual_seed(5)
    expected = theirs.sample()
    torch.manual_seed(5)
    if device.startswith("cuda"):
        torch.cuda.set_sync_debug_mode("error")
    try:
        got = ours.sample()
    finally:
        if device.startswith("cuda"):
            torch.cuda.set_sync_debug_mode("default")
    assert torch.equal(got, expected)
    assert not torch.equal(got, ours.sample())  # the stream moves on: a fresh draw differs


def _filled_ppo(speed: SpeedConfig, device: str, obs_seed: int, ppo=None):
    """A sync-free PPO of the controller's config (a new one built from seed 0 unless ``ppo``),
    its storage filled with 16 steps of 256 environments: seeded random observations, rewards,
    dones and time-outs, actions drawn by the policy from torch's global stream."""
    from tensordict import TensorDict

    from racon_warp.learning.learners import make_actor, make_critic
    from racon_warp.learning.trainer import _make_ppo

    n, steps, dim = 256, 16, 12
    g = torch.Generator().manual_seed(obs_seed)
    obs = [
        TensorDict({"policy": torch.randn(n, dim, generator=g).to(device)}, batch_size=[n]) for _ in range(steps + 1)
    ]
    if ppo is None:
        torch.manual_seed(0)
        cfg = get_config("racon").controller
        actor, critic = make_actor(obs[0], 5, cfg, sync_free=speed.sync_free), make_critic(obs[0], cfg)
        ppo = _make_ppo(actor, critic, obs[0], 5, steps, n, cfg, 0.99, device, None, speed)
    torch.manual_seed(obs_seed)
    with torch.inference_mode():
        for t in range(steps):
            ppo.act(obs[t])
            done = (torch.rand(n, generator=g) < 0.05).to(device)
            ppo.process_env_step(
                obs[t + 1],
                torch.randn(n, generator=g).to(device),
                done,
                {"time_outs": done & (torch.rand(n, generator=g) < 0.5).to(device)},
            )
        ppo.compute_returns(obs[steps])
    return ppo


@pytest.mark.slow
def test_normaliser_update_keeps_its_buffers():
    """The PPO update's normaliser steps (SyncFreePPO's DeviceCountNormalization) update the
    statistics in place (a captured step keeps reading the buffers it saw) and compute what
    rsl-rl's EmpiricalNormalization computes, bit for bit."""
    ppo = _filled_ppo(SpeedConfig(), "cpu", obs_seed=1)
    assert all(isinstance(m.obs_normalizer, DeviceCountNormalization) for m in (ppo.actor, ppo.critic))
    obs = ppo.storage.observations.flatten(0, 1)
    theirs = copy.deepcopy(ppo.actor)
    theirs.obs_normalizer = EmpiricalNormalization(ppo.actor.obs_normalizer._mean.shape[1])
    theirs.obs_normalizer.load_state_dict(ppo.actor.obs_normalizer.state_dict())
    before = [b for b in ppo.actor.buffers()]
    ppo.actor.update_normalization(obs)
    theirs.update_normalization(obs)
    assert all(a is b for a, b in zip(ppo.actor.buffers(), before))
    for (name, a), b in zip(theirs.state_dict().items(), ppo.actor.state_dict().values()):
        assert torch.equal(a, b), name
    assert not torch.equal(before[2], torch.ones_like(before[2])), "the std buffer did not change"


def test_device_count_normalization_like_copies_settings_and_statistics():
    """SyncFreePPO swaps rsl-rl's normalisers for DeviceCountNormalization.like(them): same
    settings, statistics and mode, own buffers."""
    theirs = EmpiricalNormalization(4, eps=1e-3, until=50)
    theirs.update(torch.randn(9, 4, generator=torch.Generator().manual_seed(2)))
    theirs.eval()
    ours = DeviceCountNormalization.like(theirs)
    assert (ours.eps, ours.until, ours.training) == (1e-3, 50, False)
    for (name, a), b in zip(theirs.state_dict().items(), ours.state_dict().values()):
        assert torch.equal(a, b) and a is not b, name


@pytest.mark.slow
@CUDA
def test_graphed_ppo_updates_equal_eager_updates_on_cuda():
    """PPO mini-batch steps replayed as a CUDA graph train what eager steps train: the same
    weights, statistics and step size after an update of warm-up, capture (whose call replays
    once: a capture runs nothing) and replays; after a second update replayed by the same graph
    (the normalisers updated in place in between); and after a checkpoint's optimiser state is
    loaded (new storage: captured again). Each update starts from the same seed, and the global
    random stream ends where the eager update leaves it (the graph's draws advance it alike)."""
    from racon_warp.learning.speed import load_optimizer_state

    speeds = {"eager": SpeedConfig(tf32=False, graph_ppo=False), "graphed": SpeedConfig(tf32=False)}
    ppo = {k: _filled_ppo(s, "cuda:0", obs_seed=1) for k, s in speeds.items()}
    assert ppo["eager"]._graphed is False and ppo["graphed"]._graphed is True

    def update(seed: int) -> None:
        stats, rng = {}, {}
        for k, p in ppo.items():
            torch.manual_seed(seed)  # mini-batch shuffle and the discarded draws
            stats[k] = p.update()
            rng[k] = torch.cuda.get_rng_state()
        assert not ppo["graphed"]._graph.failed, "the capture failed: the step ran eagerly"
        assert stats["graphed"] == pytest.approx(stats["eager"], rel=1e-4, abs=1e-6)
        assert torch.equal(rng["graphed"], rng["eager"]), "the graphed update left the CUDA random stream elsewhere"
        for part in ("actor", "critic"):
            eager, graphed = getattr(ppo["eager"], part).state_dict(), getattr(ppo["graphed"], part).state_dict()
            for name, a in eager.items():
                torch.testing.assert_close(
                    graphed[name], a, rtol=1e-4, atol=1e-6, msg=lambda m, part=part, name=name: f"{part} {name}: {m}"
                )
        assert ppo["graphed"].learning_rate == pytest.approx(ppo["eager"].learning_rate, rel=1e-6)

    update(10)
    graph = ppo["graphed"]._graph.graph
    assert graph is not None, "the mini-batch step was not captured"
    for k, p in ppo.items():
        _filled_ppo(speeds[k], "cuda:0", obs_seed=2, ppo=p)
    update(11)
    assert ppo["graphed"]._graph.graph is graph, "the second update captured again: an input changed"
    # a resume's path (SyncFreePPO.load): the optimiser state is replaced, the step size kept
    state = copy.deepcopy(ppo["eager"].optimizer.state_dict())
    for k, p in ppo.items():
        load_optimizer_state(p.optimizer, copy.deepcopy(state))
        p.learning_rate = 5e-4
        _filled_ppo(speeds[k], "cuda:0", obs_seed=3, ppo=p)
    update(12)
    assert ppo["graphed"]._graph.graph is not None and ppo["graphed"]._graph.graph is not graph


def test_captured_step_runs_every_call_once(monkeypatch):
    """CapturedStep's bookkeeping, on CPU with torch's CUDA graph calls replaced by a recorder
    that, as a real capture does, runs nothing while capturing: every call is one real step
    (warm-up calls eagerly, the capturing call by a replay, later calls by replays), a changed
    input sends it through warm-up and capture again, and a failed capture falls back to eager."""
    import contextlib

    from racon_warp.learning import graphs

    recorder = {"graph": None, "fail": False}

    class Graph:  # what a capture recorded: ``work``, run by each replay
        def __init__(self):
            self.work = None
            recorder["graph"] = self

        def replay(self):
            self.work()

    class Stream:
        def wait_stream(self, other):
            pass

    @contextlib.contextmanager
    def capture(graph, stream=None, capture_error_mode="global"):
        recorder["capturing"] = True
        try:
            yield
        finally:
            recorder["capturing"] = False

    fakes = {"CUDAGraph": Graph, "graph": capture, "Stream": lambda device=None: Stream(), "current_stream": lambda device=None: Stream(),
             "stream": lambda s: contextlib.nullcontext(), "device": lambda d: contextlib.nullcontext()}  # fmt: skip
    for name, fake in fakes.items():
        monkeypatch.setattr(graphs.torch.cuda, name, fake)
    recorder["capturing"] = False
    steps, weight = torch.zeros(()), [torch.ones(())]

    def step():
        work = lambda: steps.add_(1)  # noqa: E731
        if not recorder["capturing"]:
            return work()
        if recorder["fail"]:
            raise RuntimeError("operation not permitted when stream is capturing")
        recorder["graph"].work = work
        return steps

    captured = graphs.CapturedStep(torch.device("cpu"), step, lambda: [weight[0], "high"])
    for _ in range(6):
        captured()
    assert float(steps) == 6, "a call did not step once"
    assert captured.graph is not None and captured.warm_steps == graphs.CapturedStep.WARMUP_STEPS
    captured.check()
    assert captured.graph is not None, "unchanged inputs dropped the graph"
    assert captured.drops == []
    weight[0] = torch.ones(())  # a new tensor in its place, as a loaded optimiser state is
    captured.check()
    assert captured.graph is None
    assert captured.drops == ["input 0: another tensor (() at capture, () now)"], (
        "the drop does not name the input that changed"
    )
    recorder["fail"] = True
    for _ in range(5):
        captured()
    assert float(steps) == 11 and captured.failed and captured.graph is None
