"""The environment's whole control step as one CUDA graph.

A captured graph keeps reading and writing the tensors it saw at capture, so the step must update
every state tensor in place and draw nothing at random inside (the resets' draws are an input).
The CPU test guards those preconditions; the CUDA test compares a graph-stepped environment with
an eager twin, step by step.
"""

import torch

from racon_warp.learning.configs import get_config
from racon_warp.motion.registry import resolve_databases
from racon_warp.task.env import RaconEnv

from ..conftest import CUDA


def _state_tensors(env: RaconEnv) -> dict[str, torch.Tensor]:
    c = env.commands
    return {
        "episode_length": env.episode_length, "reset_uniform": env._reset_uniform, "direction": c.direction, "speed": c.speed,
        "countdown": c.countdown, "steps_since_change": c.steps_since_change,
    }  # fmt: skip


def _step(env: RaconEnv, t: int, g: torch.Generator) -> tuple:
    """Control step ``t`` with seeded random actions (a retrieval decision every interval);
    what it returned."""
    if t % env.interval == 0:
        env.decision_obs()
        env.retrieve(torch.randn(env.num_envs, env.num_retriever_actions, generator=g, device=env.torch_device))
    env.controller_obs()
    actions = 0.3 * torch.randn(env.num_envs, env.num_actions, generator=g, device=env.torch_device)
    obs, task, dones, extras = env.step(actions)
    return (
        obs["controller"].clone(), obs["retriever"].clone(), dones.clone(), obs["discriminator"].clone(), task["r_ref"].clone(),
        extras["body_pos"].clone(), env.retrieval.clip.clone(),
    )  # fmt: skip


def _drive(env: RaconEnv, steps: int, seed: int) -> list[tuple]:
    """``steps`` control steps with seeded random actions and decisions; what each returned."""
    g = torch.Generator(device=env.torch_device).manual_seed(seed)
    return [_step(env, t, g) for t in range(steps)]


def test_step_updates_state_in_place_and_draws_outside():
    env = RaconEnv(get_config("racon").env, resolve_databases(["locomotion", "cartwheel"]), 8, seed=0)
    before = {k: v.data_ptr() for k, v in _state_tensors(env).items()}
    _drive(env, 2 * env.interval, seed=1)
    env.load_state_dict(env.state_dict())
    after = {k: v.data_ptr() for k, v in _state_tensors(env).items()}
    assert after == before, "a state tensor was replaced instead of updated in place"
    # the resets of a step take their draws from the step's uniform buffer: the same draws give
    # the same resets
    state, u = env.state_dict(), env._reset_uniform.clone()
    everyone = torch.ones(env.num_envs, dtype=torch.bool)
    env.reset(everyone, u)
    first = (env.retrieval.clip.clone(), env.commands.speed.clone())
    env.load_state_dict(state)
    env.reset(everyone, u)
    assert torch.equal(first[0], env.retrieval.clip) and torch.equal(first[1], env.commands.speed)


@CUDA
def test_graph_step_equals_eager_step_on_cuda():
    """Each step of the captured environment equals an eager twin's step from the same state.

    The twin is put into the graphed environment's state before every step (its whole state:
    physics with the solver's warm start, clips, commands, episode clocks), because two worlds
    stepped apart can drift: MuJoCo-Warp accumulates with float atomics, whose order varies on a
    GPU, and a foot near the contact threshold turns that rounding into a different contact (on
    an H200 and an H100 the earlier form of this test, stepping the two apart, differed from
    step 3 on). Both draw the same random numbers (fixed-size draws from equal seeds), so resets
    and retrievals match."""
    dbs = resolve_databases(["locomotion", "cartwheel"])
    cfg = get_config("racon")
    graphed = RaconEnv(cfg.env, dbs, 64, "cuda:0", seed=3, capture_step=True)
    eager = RaconEnv(cfg.env, dbs, 64, "cuda:0", seed=3, capture_step=False)
    ga, gb = (torch.Generator(device="cuda:0").manual_seed(4) for _ in range(2))
    resets = 0
    for t in range(3 * graphed.interval):
        eager.load_state_dict(graphed.state_dict())
        x, y = _step(graphed, t, ga), _step(eager, t, gb)
        resets += int(y[1].sum())
        for name, u, v in zip(("obs", "retriever_obs", "dones", "disc_sample", "r_ref", "body_pos", "clip"), x, y):
            err = (u.float() - v.float()).abs()
            bad = err > 1e-4 + 1e-4 * v.float().abs()
            assert not bool(bad.any()), (
                f"step {t} ({int(y[1].sum())} resets): {name} differs in {int(bad.any(-1).sum()) if bad.dim() > 1 else int(bad.sum())} "
                f"environments, max abs difference {float(err.max()):.3g} at {tuple(int(i) for i in (err == err.max()).nonzero()[0])}"
            )
    assert graphed._graph is not None and graphed._graph.graph is not None, "the step was not captured"
    assert resets > 0, "no reset happened: the test would not cover the reset path"
    # a changed command mode invalidates the capture: the graph is captured again
    graphed.set_commands(
        torch.tensor([[0.0, 1.0]], device="cuda:0").expand(64, 2), torch.full((64,), 1.0, device="cuda:0")
    )
    for t in range(2):
        _step(graphed, t, ga)
    assert graphed._graph.graph is not None and graphed._graph.valid_for(graphed)


def test_reset_never_draws_a_zero_weight_database():
    # weights whose float32 CDF ends just below 1 (0.99999994): the largest uniform draw
    # (1 - 2**-24) lies past the last entry, where the search must not fall on the trailing
    # zero-weight database
    from racon_warp.task.config import DatabaseConfig

    loco, cart = resolve_databases(["locomotion", "cartwheel"]).values()
    cfg = get_config("racon").with_env(databases=DatabaseConfig(names=("a", "b", "c"), weights=(0.2, 0.1, 0.0)))
    env = RaconEnv(cfg.env, {"a": loco, "b": cart, "c": loco}, 4, seed=0)
    assert float(env._database_cdf[-1]) < 1.0, "the weights no longer give the rounding this test needs"
    u = torch.full((env.num_envs, env._reset_uniform.shape[1]), 0.5)
    u[:, 0] = torch.tensor([0.0, 0.8, 0.99999994, 1.0 - 2.0**-24])  # the CDF is (2/3, 1 - 2**-24, 1 - 2**-24)
    env.reset(torch.ones(env.num_envs, dtype=torch.bool), u)
    assert env.retrieval.database.tolist()[:2] == [0, 1] and 2 not in env.retrieval.database.tolist()


def test_step_graph_key_keeps_its_motion_tables_alive():
    # a graph bakes in its motion tables' pointers: it holds the tables (so that their memory
    # is not reused while the graph can replay) and is invalid once the environment's differ
    import gc
    import weakref

    from racon_warp.task.env import _StepGraph

    dbs = resolve_databases(["locomotion", "cartwheel"])
    env = RaconEnv(get_config("racon").env, dbs, 4, seed=0)
    graph = _StepGraph(env)
    first = weakref.ref(env.retrieval.table)
    env.retrieval.add_database("plug-in", dbs["locomotion"])
    env.decision_obs()  # the commands follow the new table
    gc.collect()
    assert first() is not None and not graph.valid_for(env)
