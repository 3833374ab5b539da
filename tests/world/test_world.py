"""The batched character world (CPU; the CUDA variants run where a GPU is present)."""

import numpy as np
import pytest
import torch

from racon_warp import quat
from racon_warp.character.kinematics import forward_kinematics_numpy
from racon_warp.sim import CharacterWorld, WorldConfig
from racon_warp.sim import world as world_module

from ..conftest import CUDA, DEVICES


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
    with pytest.raises(ValueError, match=r"a mask must have shape \(4,\), got \(3,\)"):
        world4.reset(torch.ones(3, dtype=torch.bool), torch.zeros(4, 3), torch.zeros(4, 4), torch.zeros(4, 28))


@CUDA
def test_cuda_graph_matches_eager():
    """Each control step replayed from the world's CUDA graph equals an eager twin's step from
    the same state. The twin is put into the graphed world's state before every step, because
    two GPU worlds stepped apart drift: MuJoCo-Warp accumulates with float atomics whose order
    varies, so two *eager* worlds differ by ~1e-6 after one step (on an H100; docs/benchmarks.md), and falling
    characters' contacts amplify that (0.12 m after 30 steps of random targets, same card)."""
    graphed, eager = (CharacterWorld(WorldConfig(capture_graph=g), num_envs=8, device="cuda:0") for g in (True, False))
    assert graphed.graph is not None and eager.graph is None
    gen = torch.Generator(device="cuda:0").manual_seed(0)
    graphed.reset(torch.arange(8, device="cuda:0"), *graphed.rest_pose(8))
    for t in range(30):
        eager.load_state_dict(graphed.state_dict())
        targets = 0.3 * torch.randn(8, 28, generator=gen, device="cuda:0")
        for w in (graphed, eager):
            w.targets.copy_(targets)
            w.step()
        for name in ("body_pos", "body_lin_vel", "terminated"):
            a, b = getattr(graphed, name), getattr(eager, name)
            torch.testing.assert_close(
                a.float(), b.float(), atol=1e-4, rtol=1e-4, msg=lambda m, t=t, name=name: f"step {t}, {name}: {m}"
            )


def test_masked_reset_equals_indexed_reset(world4):
    w = world4
    skel = w.skeleton
    rng = np.random.default_rng(5)
    dofs = torch.tensor(
        rng.uniform(0.3 * skel.dof_lower, 0.3 * skel.dof_upper, size=(4, skel.num_dofs)), dtype=torch.float32
    )
    pos = torch.tensor([[0.0, 0.0, 1.0], [1.0, 1.0, 1.1], [2.0, 0.0, 1.0], [0.5, -1.0, 0.95]])
    rot = torch.tensor(quat.normalize(rng.normal(size=(4, 4))), dtype=torch.float32)
    w.reset(torch.arange(4), *w.rest_pose(4))
    w.step()
    kept = w.body_pos[[0, 2]].clone()
    w.reset(torch.tensor([False, True, False, True]), pos, rot, dofs)
    assert torch.equal(w.body_pos[[0, 2]], kept)
    after_where = w.body_pos[[1, 3]].clone()
    w.reset(torch.tensor([1, 3]), pos[[1, 3]], rot[[1, 3]], dofs[[1, 3]])
    torch.testing.assert_close(w.body_pos[[1, 3]], after_where)


def test_hands_may_touch_per_world():
    """A hand on the ground ends the episode only in the worlds whose flag forbids it: two
    characters in the same cartwheel pose (hand down, nothing else but feet near the ground)."""
    from racon_warp.character import FOOT_BODIES, HAND_BODIES
    from racon_warp.motion import load_motion

    from ..conftest import motion_file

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
    w._observe()
    assert all(int(w.touch_mask[i]) & sum(1 << h for h in hands) for i in range(2)), (
        "a hand should touch in both worlds"
    )
    assert w.terminated.tolist() == [0, 1]


def test_velocities_are_those_of_the_body_origins(monkeypatch):
    """Every linear velocity view equals the central difference of the positions the views
    report (the body origins). The centre-of-mass velocities Newton holds differ from it by
    omega x (R com), here up to ~1 m/s: the test tells the two conventions apart."""
    import warp as wp

    monkeypatch.setattr(world_module, "CONTROL_HZ", 960.0)  # short steps: differences approach derivatives
    w = CharacterWorld(WorldConfig(substeps=1), num_envs=2)
    root_pos, root_rot, dofs = w.rest_pose(2)
    root_pos[:, 2] = 3.0  # clear of the ground
    ang = torch.tensor([[6.0, -3.0, 0.0], [0.0, 4.0, 5.0]])
    w.reset(torch.arange(2), root_pos, root_rot, dofs, root_lin_vel=torch.zeros(2, 3), root_ang_vel=ang)
    positions, velocities, com_velocities = [], [], []
    for _ in range(3):
        w.step()
        positions.append(w.body_pos.clone())
        velocities.append(w.body_lin_vel.clone())
        com_velocities.append(wp.to_torch(w.state_0.body_qd).view(2, -1, 6)[..., :3].clone())
    central = (positions[2] - positions[0]) / (2 * w.config.physics_dt)
    torch.testing.assert_close(velocities[1], central, atol=0.03, rtol=0)  # O(dt) integrator error: 0.01
    torch.testing.assert_close(w.root_lin_vel, w.body_lin_vel[:, 0])
    assert (com_velocities[1] - central).abs().max() > 0.5


def test_reset_velocities_round_trip(world4):
    """reset takes the same convention the views report: what goes in comes back out."""
    w = world4
    rng = np.random.default_rng(7)
    root_pos, root_rot, dofs = w.rest_pose(4)
    root_pos[:, 2] = 2.0
    root_rot = torch.tensor(quat.normalize(rng.normal(size=(4, 4))), dtype=torch.float32)
    lin, ang, dof_vel = (torch.tensor(rng.normal(size=s), dtype=torch.float32) for s in ((4, 3), (4, 3), (4, 28)))
    w.reset(torch.arange(4), root_pos, root_rot, dofs, lin, 3.0 * ang, dof_vel)
    torch.testing.assert_close(w.root_lin_vel, lin, atol=1e-5, rtol=0)
    torch.testing.assert_close(w.root_ang_vel, 3.0 * ang, atol=1e-6, rtol=0)
    torch.testing.assert_close(w.dof_vel, dof_vel, atol=0, rtol=0)


@pytest.mark.parametrize("substeps", [2, 3])
def test_substeps_end_in_the_viewed_state(substeps, monkeypatch):
    """One control step of k substeps equals k steps of one substep at the same physics rate,
    read through the same views (odd counts route through a third state, no copy)."""
    many = CharacterWorld(WorldConfig(substeps=substeps), num_envs=2)
    single = CharacterWorld(WorldConfig(substeps=1), num_envs=2)
    gen = torch.Generator().manual_seed(substeps)
    for w in (many, single):
        w.reset(torch.arange(2), *w.rest_pose(2))
    for _ in range(4):
        targets = 0.3 * torch.randn(2, 28, generator=gen)
        many.targets.copy_(targets)
        single.targets.copy_(targets)
        many.step()
        with monkeypatch.context() as m:  # the single-substep world at k times the control rate
            m.setattr(world_module, "CONTROL_HZ", world_module.CONTROL_HZ * substeps)
            for _ in range(substeps):
                single.step()
    assert many.root_pos.data_ptr() == wp_ptr(many.state_0.joint_q)
    torch.testing.assert_close(many.body_pos, single.body_pos, atol=1e-5, rtol=0)
    torch.testing.assert_close(many.body_lin_vel, single.body_lin_vel, atol=1e-4, rtol=0)


def wp_ptr(array) -> int:
    import warp as wp

    return wp.to_torch(array).data_ptr()


def test_load_state_dict_restores_the_velocity_views(world4):
    w = world4
    w.reset(torch.arange(4), *w.rest_pose(4))
    w.targets.copy_(0.3 * torch.randn(4, 28, generator=torch.Generator().manual_seed(3)))
    for _ in range(3):
        w.step()
    saved, lin, body = w.state_dict(), w.root_lin_vel.clone(), w.body_lin_vel.clone()
    for _ in range(3):
        w.step()
    assert not torch.equal(w.body_lin_vel, body)
    w.load_state_dict(saved)
    assert torch.equal(w.root_lin_vel, lin) and torch.equal(w.body_lin_vel, body)


def test_constraint_capacity_overflow_is_counted():
    """Limp characters lying on the ground need ~130 constraint rows: a world with room for 8
    counts every world whose physics dropped rows, once (the read starts a new count); one with
    room for all of them counts none, and capacity alone changes nothing (bit-identical steps)."""

    def lie_down(max_constraints: int) -> tuple[CharacterWorld, torch.Tensor]:
        w = CharacterWorld(WorldConfig(max_constraints=max_constraints, pd_gain_scale=0.0), num_envs=4)
        for _ in range(45):
            w.step()
        return w, w.body_pos.clone()

    small, _ = lie_down(8)
    assert int(small.terminated.sum()) == 4
    assert int(small.overflowed_worlds()) == 4
    assert int(small.overflowed_worlds()) == 0  # counted once; no step since
    roomy, pos = lie_down(WorldConfig().max_constraints)
    assert int(roomy.overflowed_worlds()) == 0
    _, pos_larger = lie_down(2 * WorldConfig().max_constraints)
    assert torch.equal(pos, pos_larger)


@pytest.mark.parametrize("device", DEVICES)
def test_preloads_load_exactly_what_the_build_and_first_step_use(device, monkeypatch):
    """The world preload before the build (a throwaway two-character world built and stepped
    with its launches recorded instead of run, then the recorded modules and the module-level
    list loaded in parallel) loads every module variant the real build uses, so that none
    compiles alone there; the step preload before the warm-up step adds at most the few whose
    kernels depend on the number of worlds (MuJoCo-Warp's broadphase), and the warm-up step and
    the graph capture use nothing that neither loaded; and nothing is preloaded that neither the
    world nor the environment (PRELOAD_MODULES) uses, but the throwaway world's variants of
    those few (a module no one runs only lengthens the cold start). Compared as the variants
    (module, block size) each phase asks for, so that modules other tests of this process have
    loaded do not hide a gap."""
    from warp._src.context import Module

    from racon_warp import warp_preload

    monkeypatch.delenv("RACON_PRELOAD", raising=False)
    monkeypatch.setattr(warp_preload, "_preloaded", set())  # this process's first world, again
    real_world_preload, real_step_preload, real_load = (
        world_module.preload_world_modules,
        world_module.preload_step_modules,
        Module.load,
    )
    phase = {"now": "before"}
    used = {"before": set(), "preload": set(), "build": set(), "step preload": set(), "first step": set()}

    def load_spy(self, device, block_dim=None, *args, **kwargs):
        used[phase["now"]].add((self.name, block_dim if block_dim is not None else self.options["block_dim"]))
        return real_load(self, device, block_dim, *args, **kwargs)

    def in_phase(name, then, real):
        def run(*args):
            phase["now"] = name
            result = real(*args)
            phase["now"] = then
            return result

        return run

    listed, real_parallel = set(), warp_preload._load_in_parallel  # the world preload's list

    def parallel_spy(modules):  # what the preload names, to tell a stray load from a listed one
        modules = list(modules)
        if phase["now"] == "preload":
            listed.update((m.name, b if b is not None else m.options["block_dim"]) for m, _, b in modules)
        return real_parallel(modules)

    monkeypatch.setattr(Module, "load", load_spy)
    monkeypatch.setattr(warp_preload, "_load_in_parallel", parallel_spy)
    monkeypatch.setattr(world_module, "preload_world_modules", in_phase("preload", "build", real_world_preload))
    monkeypatch.setattr(world_module, "preload_step_modules", in_phase("step preload", "first step", real_step_preload))
    world = CharacterWorld(WorldConfig(), num_envs=4, device=device)
    monkeypatch.setattr(Module, "load", real_load)
    preloaded, step_preloaded = used["preload"], used["step preload"]
    assert world.times.preload_modules == len(listed) > 40  # MuJoCo-Warp's closures, Newton's and ours
    # a module the throwaway world loads itself, outside the list, compiles alone (on CUDA at
    # 61cbc89 one did: 59 listed, 60 loaded; this names it)
    assert preloaded == listed, (
        f"loaded in the preload, not listed: {sorted(preloaded - listed)}; listed, not loaded: {sorted(listed - preloaded)}"
    )
    assert used["build"] - preloaded == set(), "compiled alone in the build"
    assert len(step_preloaded - preloaded) <= 2, "the throwaway world named too few of the step's modules: " + str(
        sorted(step_preloaded - preloaded)
    )
    assert used["first step"] - preloaded - step_preloaded == set(), "compiled alone in the warm-up step or the capture"
    # the throwaway world's variants of the kernels that depend on the number of worlds are the
    # only ones allowed to go unused (a per-model module is named <factory>_<hash>)
    family = lambda name: name.rsplit("_", 1)[0]  # noqa: E731
    names = lambda variants: {name for name, _ in variants}  # noqa: E731
    in_vain = names(preloaded) - names(used["build"]) - names(step_preloaded) - set(warp_preload.PRELOAD_MODULES)
    in_vain = {name for name in in_vain if family(name) not in {family(m) for m in names(step_preloaded - preloaded)}}
    assert in_vain == set(), "preloaded but unused: " + str(sorted(in_vain))


def test_preloads_leave_every_step_unchanged(monkeypatch):
    """The preloads' dry runs run no kernel of the real world and leave no trace: a world built
    with both (the throwaway world's included) equals one built without, bit for bit, after the
    build and through 20 steps of random targets (falls and contacts included)."""
    from racon_warp import warp_preload

    monkeypatch.delenv("RACON_PRELOAD", raising=False)
    monkeypatch.setattr(warp_preload, "_preloaded", set())
    preloaded = CharacterWorld(WorldConfig(), num_envs=4)
    assert preloaded.times.preload_modules > 40 and preloaded.times.step_modules > 10
    monkeypatch.setattr(world_module, "preload_world_modules", lambda device, dry_build: (0, 0.0))
    monkeypatch.setattr(world_module, "preload_step_modules", lambda step: (0, 0.0))
    plain = CharacterWorld(WorldConfig(), num_envs=4)
    assert plain.times.preload_modules == plain.times.step_modules == 0
    gen = torch.Generator().manual_seed(0)
    for t in range(21):
        a, b = preloaded.state_dict(), plain.state_dict()
        for name in a:
            assert torch.equal(a[name], b[name]), f"after {t} steps: {name} differs"
        targets = 0.5 * torch.randn(4, 28, generator=gen)
        for w in (preloaded, plain):
            w.targets.copy_(targets)
            w.step()


def test_an_overflow_in_an_early_substep_is_counted(monkeypatch):
    """MuJoCo-Warp clears its overflow flags at the start of every substep, so an overflow of
    any substep but the last must be collected before the next one: here the solver's flags of
    world 1 are set after the first of the four substeps of one control step only, and that
    world is counted."""
    world = CharacterWorld(WorldConfig(), num_envs=4)
    assert world.config.substeps == 4
    assert int(world.overflowed_worlds()) == 0
    real_step, calls = world.solver.step, []

    def step_then_overflow_world_1(*args, **kwargs):
        real_step(*args, **kwargs)
        calls.append(1)
        if len(calls) == 1:
            flags = world.solver.mjw_data.overflow
            flags.assign(np.array([0, 1, 0, 0], np.int32))

    monkeypatch.setattr(world.solver, "step", step_then_overflow_world_1)
    world.step()
    assert len(calls) == 4
    assert int(world.overflowed_worlds()) == 1
