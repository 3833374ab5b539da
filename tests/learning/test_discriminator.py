import pytest
import torch

from racon_warp.learning.discriminator import (
    AMP_CONFIG,
    DemoSampler,
    Discriminator,
    DiscriminatorConfig,
    DiscriminatorTrainer,
    gradient_penalty,
    shuffled_triples,
)
from racon_warp.motion import load_motion
from racon_warp.motion.database import MotionDatabase
from racon_warp.retrieval.table import FrameTable
from racon_warp.task.features import FeatureLayout

from ..conftest import motion_file


@pytest.fixture(scope="module")
def walk_db():
    return MotionDatabase.build(
        "walk",
        [
            load_motion(motion_file(f)).resampled(30).ground_aligned()
            for f in (
                "deepmimic/humanoid3d_walk.txt",
                "pybullet_walker/turn_left0.txt",
                "pybullet_walker/turn_right0.txt",
            )
        ],
    )


def sampler(dbs, history, weights=None, seed=0):
    dbs = dbs if isinstance(dbs, list) else [dbs]
    return DemoSampler(FrameTable.build(dbs, "cpu"), history, dbs[0].clip_frames, weights, seed=seed)


@pytest.mark.slow
def test_separates_real_from_shuffled_triples(walk_db):
    torch.manual_seed(0)
    dim = FeatureLayout.for_skeleton().dim
    config = DiscriminatorConfig(hidden_dims=(256, 128), learning_rate=1e-3, batch_size=128, w_gp=1.0)
    disc = Discriminator(dim, config)
    demo = sampler(walk_db, 3, seed=1)
    trainer = DiscriminatorTrainer(disc, demo, 256, seed=2)
    gen = torch.Generator().manual_seed(3)
    for _ in range(100):  # reaches about 0.96 (300 updates of 256: 0.995, 6x the time)
        trainer.update(shuffled_triples(demo.sample(128), dim, gen), steps=1)
    with torch.no_grad():
        real = demo.sample(2000)
        fake = shuffled_triples(demo.sample(2000), dim, gen)
        acc = 0.5 * ((disc(real) > 0).float().mean() + (disc(fake) < 0).float().mean())
    assert acc > 0.9, f"accuracy {acc:.3f}"


def test_gradient_penalty_equals_per_sample_autograd(walk_db):
    torch.manual_seed(1)
    dim = FeatureLayout.for_skeleton().dim
    disc = Discriminator(dim, DiscriminatorConfig(hidden_dims=(64, 32)))
    x = torch.randn(7, disc.input_dim)
    gp = gradient_penalty(disc, x)
    norms = []
    for i in range(len(x)):
        jac = torch.autograd.functional.jacobian(lambda v: disc.logits_normalized(v[None])[0], x[i])
        norms.append(jac.square().sum())
    torch.testing.assert_close(gp, torch.stack(norms).mean(), rtol=1e-5, atol=1e-7)


def test_amp_variant_and_validation(walk_db):
    dim = FeatureLayout.for_skeleton().dim
    amp = Discriminator(dim, AMP_CONFIG)
    assert amp.input_dim == 2 * dim
    sample = sampler(walk_db, 2).sample(5)
    assert amp(sample).shape == (5,)
    with pytest.raises(ValueError, match=f"must have {2 * dim} features"):
        amp(torch.zeros(3, 3 * dim))
    with pytest.raises(ValueError, match="history must be >= 2"):
        DiscriminatorConfig(history=1)
    with pytest.raises(ValueError, match="DiscriminatorConfig.loss must be one of lsq, bce"):
        DiscriminatorConfig(loss="wasserstein")


@pytest.mark.slow
def test_lsq_loss_trains(walk_db):
    dim = FeatureLayout.for_skeleton().dim
    disc = Discriminator(dim, DiscriminatorConfig(hidden_dims=(64, 64), loss="lsq", learning_rate=1e-3, batch_size=64))
    demo = sampler(walk_db, 3)
    trainer = DiscriminatorTrainer(disc, demo, 64)
    gen = torch.Generator().manual_seed(0)
    first = trainer.update(shuffled_triples(demo.sample(64), dim, gen))
    for _ in range(50):
        last = trainer.update(shuffled_triples(demo.sample(64), dim, gen))
    assert last["disc/loss"] < first["disc/loss"]
    assert all(v == v for v in last.values())  # finite, not NaN


def test_demonstrations_follow_the_database_weights(walk_db):
    """Demo samples cover the databases with the environments' assignment probabilities, not in
    proportion to their clip counts (a small database would otherwise be almost never shown)."""
    small = MotionDatabase.build(
        "small", [load_motion(motion_file("deepmimic/humanoid3d_run.txt")).resampled(30).ground_aligned()]
    )
    assert small.num_clips * 5 < walk_db.num_clips
    demo = sampler([walk_db, small], 2, weights=[1.0, 1.0], seed=4)
    frames = demo.frame_indices(20000)
    share_small = (frames >= walk_db.num_frames).float().mean().item()
    assert abs(share_small - 0.5) < 0.02, share_small
    demo = sampler([walk_db, small], 2, weights=[3.0, 1.0], seed=4)
    share_small = (demo.frame_indices(20000) >= walk_db.num_frames).float().mean().item()
    assert abs(share_small - 0.25) < 0.02, share_small


def test_update_steps_scale_with_the_rollout():
    c = DiscriminatorConfig(batch_size=4096, epochs=2.0, max_updates=200)
    assert c.update_steps(8192 * 56) == 200  # capped
    assert c.update_steps(4096 * 56) == 112
    assert c.update_steps(100) == 1


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_graphed_steps_equal_eager_steps_on_cuda(walk_db):
    """Discriminator steps replayed as a CUDA graph compute what eager steps do: the same weights,
    normaliser and statistics after warm-up, capture and replays; and again after a CPU
    optimiser's checkpoint is loaded (new storage: a fresh capture; its host-side step counts
    moved to the device) and the step size cut (read by the graph)."""
    import copy

    from racon_warp.learning.speed import SpeedConfig, float_learning_rates, load_optimizer_state

    dim = FeatureLayout.for_skeleton().dim
    config = DiscriminatorConfig(hidden_dims=(64, 32), learning_rate=1e-3, batch_size=64)
    table = FrameTable.build([walk_db], "cuda")

    def trainer(graph: bool) -> DiscriminatorTrainer:
        torch.manual_seed(0)
        disc = Discriminator(dim, config).cuda()
        demo = DemoSampler(table, 3, walk_db.clip_frames, seed=1)
        return DiscriminatorTrainer(
            disc, demo, 256, device="cuda", seed=2, speed=SpeedConfig(tf32=False, graph_discriminator=graph)
        )

    eager, graphed = trainer(False), trainer(True)
    assert eager._graph is None and graphed._graph is not None
    policy = torch.randn(256, 3 * dim, device="cuda", generator=torch.Generator("cuda").manual_seed(4))

    def same_state():
        for (name, a), b in zip(eager.disc.state_dict().items(), graphed.disc.state_dict().values()):
            torch.testing.assert_close(b, a, rtol=1e-5, atol=1e-6, msg=lambda m, name=name: f"{name}: {m}")

    stats = [t.update(policy, steps=6) for t in (eager, graphed)]  # 3 warm-up steps, a capture, 2 replays
    first_graph = graphed._graph.graph
    assert first_graph is not None
    same_state()
    assert stats[1] == pytest.approx(stats[0], rel=1e-4, abs=1e-6)
    weights = [p.data_ptr() for p in graphed.disc.parameters()]

    # a checkpoint of a default (CPU) optimiser: host-side step counts, fused and capturable off
    saved = copy.deepcopy(float_learning_rates(eager.optimizer.state_dict()))
    saved["state"] = {k: {f: v.cpu() for f, v in st.items()} for k, st in saved["state"].items()}
    for group in saved["param_groups"]:
        group.update(fused=None, capturable=False)
    for t in (eager, graphed):
        t.disc.load_state_dict(eager.disc.state_dict())
        load_optimizer_state(t.optimizer, copy.deepcopy(saved))
        assert all(st["step"].is_cuda for st in t.optimizer.state.values())
        for group in t.optimizer.param_groups:
            group["lr"] *= 0.5
    stats = [t.update(policy, steps=5) for t in (eager, graphed)]
    assert graphed._graph.graph is not None and graphed._graph.graph is not first_graph
    assert [p.data_ptr() for p in graphed.disc.parameters()] == weights
    same_state()
    assert stats[1] == pytest.approx(stats[0], rel=1e-4, abs=1e-6)
