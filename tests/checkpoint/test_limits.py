"""Issue 34, checkpoints: every value a checkpoint gives is checked against a named limit before
it is used, and a policy whose actions are not finite is refused. Each hostile checkpoint is
an edit of a real one written here (none is committed); each must end in one ``racon: error:``
line naming the file, with exit status 2, before anything is built from the bad value."""

from __future__ import annotations

import re

import pytest
import torch

from racon_warp.learning.checkpoint import CheckpointError, check_rng_state, load_checkpoint, save_checkpoint

from ..cli.test_user_errors import assert_one_error, run
from ..conftest import motion_file, trainer_of

pytestmark = [
    pytest.mark.slow,
    pytest.mark.usefixtures("fresh_log_handlers"),
]  # builds worlds and plays or evaluates through them


@pytest.fixture(scope="module")
def real(tmp_path_factory):
    """An untrained checkpoint of 2 environments on the walk (the paper's networks), and that
    database as a file for ``play`` and ``eval``."""
    from racon_warp.learning.configs import get_config
    from racon_warp.motion import load_motion
    from racon_warp.motion.database import MotionDatabase
    from racon_warp.task.env import RaconEnv

    out = tmp_path_factory.mktemp("bounded")
    db = MotionDatabase.build(
        "locomotion", [load_motion(motion_file("deepmimic/humanoid3d_walk.txt")).resampled(30).ground_aligned()]
    )
    db.save(out / "locomotion.npz")
    cfg = get_config("racon")
    trainer_of(cfg, RaconEnv(cfg.env, {"locomotion": db}, 2)).checkpoints.save(out / "ckpt.pt")
    (out / "walk.json").write_text('{"commands": [{"t": 0.0, "direction_deg": 0, "speed": 1.0}], "duration_s": 1.0}')
    return {"dir": out, "ckpt": out / "ckpt.pt", "db": str(out / "locomotion.npz"), "script": str(out / "walk.json")}


def edited(real, tmp_path, edit, name="evil.pt"):
    """The real checkpoint with ``edit(state)`` applied, written by ``torch.save`` as another
    program could (racon's writer checks what it writes and would refuse most of these)."""
    state = load_checkpoint(real["ckpt"])
    edit(state)
    torch.save(state, tmp_path / name)
    return tmp_path / name


def _config(key, value):
    def edit(state):
        *groups, leaf = key.split(".")
        node = state["config"]
        for g in groups:
            node = node.setdefault(g, {})
        node[leaf] = value

    return edit


def _set(key, value):
    def edit(state):
        state[key[0]][key[1]] = value

    return edit


ABSURD = [
    # (case, edit, the limit the error line must name)
    ("160 GB of hidden layers", _config("controller.hidden_dims", [200000, 200000]), "MAX_NETWORK_WIDTH"),
    ("sixteen layers of 8192", _config("controller.hidden_dims", [8192] * 16), "MAX_NETWORK_WEIGHTS"),
    ("14e9 steps per iteration", _config("steps_per_iteration", 14 * 10**9), "MAX_STEPS_PER_ITERATION"),
    ("an episode of 1e300 s", _config("env.episode_s", 1e300), "MAX_EPISODE_S"),
    ("2^40 observations", _set(("obs_dims", "controller"), 2**40), "MAX_OBS_DIM"),
    ("10^9 actions", _set(("action_dims", "controller"), 10**9), "MAX_ACTION_DIM"),
    ("iteration 2^63 - 1", lambda s: s.update(iteration=2**63 - 1), "MAX_ITERATION"),
    ("a discriminator batch of 10^12", _config("discriminator.batch_size", 10**12), "MAX_DISC_BATCH"),
]


@pytest.mark.parametrize("case, edit, limit", ABSURD, ids=[c[0] for c in ABSURD])
def test_absurd_values_are_one_line_naming_file_field_and_limit(real, tmp_path, capsys, monkeypatch, case, edit, limit):
    """`racon export policy` (the command that builds the networks and nothing else) refuses
    each before a layer is made: no module is constructed from the bad value."""
    path = edited(real, tmp_path, edit)
    built = []
    monkeypatch.setattr(
        torch.nn.Linear, "__init__", lambda *a, **k: built.append(a) or pytest.fail("a layer was built")
    )
    code, err = run(capsys, "export", "policy", path, "--out", tmp_path / "exported")
    assert_one_error(code, err, limit)
    assert str(path) in err[-1] and len(err[-1]) <= 420, err
    assert not (tmp_path / "exported").exists()


def test_a_config_that_declares_more_weights_than_stored_is_refused_before_building(real, tmp_path, capsys):
    """Widths inside the limit, but a network the file's weights cannot fill: refused by what
    is stored, not by what a layer of 8,192 would take."""
    path = edited(real, tmp_path, _config("controller.hidden_dims", [8192, 8192]))
    code, err = run(capsys, "export", "policy", path, "--out", tmp_path / "exported")
    assert_one_error(code, err, "key 'config.controller.hidden_dims' [8192, 8192] with")
    assert "stores" in err[-1]


def test_garbage_generator_state_is_refused_naming_the_key(real, tmp_path):
    """Bytes of the right count that are no mt19937 state (its index past 624): torch raised
    'Invalid mt19937 state' on --resume; now the checkpoint is refused before any state is set."""
    state = load_checkpoint(real["ckpt"])
    rng = state["rng"]
    garbage = torch.full_like(rng["torch"], 0xFF)
    before = torch.get_rng_state()
    with pytest.raises(CheckpointError, match=r"key 'rng.torch' is not a generator state of this torch"):
        check_rng_state(dict(rng, torch=garbage), {}, "evil.pt")
    assert torch.equal(torch.get_rng_state(), before)
    check_rng_state(rng, {}, "good.pt")  # the real one passes
    # in the file: refused as it is read, before a resume builds its environment
    for key, edited_rng in (
        ("rng.torch", dict(rng, torch=garbage)),
        ("rng.generators.evil", dict(rng, generators={**rng["generators"], "evil": garbage})),
    ):
        save = {**state, "rng": edited_rng}
        torch.save(save, tmp_path / "evil.pt")
        with pytest.raises(
            CheckpointError, match=rf"evil.pt: key '{re.escape(key)}' is not a generator state of this torch"
        ):
            load_checkpoint(tmp_path / "evil.pt")


def test_a_negative_normaliser_std_is_refused(real, tmp_path, capsys):
    """A std of -0.5 made every action non-finite or inflated, and eval exited 0: the writer
    refuses to write it, and a file another program wrote is refused on load."""
    state = load_checkpoint(real["ckpt"])
    state["controller"]["actor_state_dict"]["obs_normalizer._std"][0, 3] = -0.5
    with pytest.raises(CheckpointError, match=r"obs_normalizer._std' must be >= 0 everywhere \(a spread\), got -0.5"):
        save_checkpoint(state, tmp_path / "evil.pt")
    torch.save(state, tmp_path / "evil.pt")  # as another program could write it
    for command in (
        ["export", "policy", tmp_path / "evil.pt", "--out", tmp_path / "x"],
        ["play", tmp_path / "evil.pt", "--headless", "--script", real["script"], "--frames", "2", "--db", real["db"]],
    ):
        code, err = run(capsys, *command)
        assert_one_error(
            code, err, f"{tmp_path / 'evil.pt'}: key 'controller.actor_state_dict.obs_normalizer._std' must be >= 0"
        )


def _huge_weight(state):
    state["controller"]["actor_state_dict"]["mlp.0.weight"][0, 0] = 3e38


def _overflow_off_the_mean(state):
    """Finite near the normaliser's mean (what the load-time probe tries), not finite for the
    observations play really meets: observation 0's mean is 10^6 with spread 0, so a real value
    near 0 normalises to -10^8, and a first-layer weight of -1e32 takes it past float32 (to
    +inf, which ELU keeps)."""
    actor = state["controller"]["actor_state_dict"]
    actor["obs_normalizer._mean"][0, 0] = 1e6
    actor["obs_normalizer._std"][0, 0] = 0.0
    actor["obs_normalizer._var"][0, 0] = 0.0
    actor["mlp.0.weight"][:, 0] = -1e32


def test_a_policy_whose_actions_overflow_is_refused_at_load(real, tmp_path, capsys):
    """One weight of 3e38 (finite, so the file's checks pass it): eval, play and export policy
    exited 0 with NaN actions at every step; each now stops with one line naming the file."""
    path = edited(real, tmp_path, _huge_weight)
    needle = f"{path}: the controller's actions are not finite (NaN or inf)"
    for command in (
        ["export", "policy", path, "--out", tmp_path / "x"],
        ["play", path, "--headless", "--script", real["script"], "--frames", "2", "--db", real["db"]],
        ["eval", path, "--num-envs", "2", "--seconds", "0.5", "--db", real["db"], "--quiet"],
    ):
        code, err = run(capsys, *command)
        assert_one_error(code, err, needle)
    assert not (tmp_path / "x").exists()


def test_non_finite_actions_during_play_stop_the_command(real, tmp_path, capsys):
    path = edited(real, tmp_path, _overflow_off_the_mean)
    code, err = run(capsys, "export", "policy", path, "--out", tmp_path / "x")  # the probe near the mean passes
    assert code == 0, err
    log = tmp_path / "retrievals.jsonl"
    for command in (
        [
            "play",
            path,
            "--headless",
            "--script",
            real["script"],
            "--frames",
            "20",
            "--db",
            real["db"],
            "--log",
            log,
            "--quiet",
        ],
        ["eval", path, "--num-envs", "2", "--seconds", "0.5", "--db", real["db"], "--quiet"],
    ):
        code, err = run(capsys, *command)
        assert_one_error(code, err, f"{path}: the controller's actions are not finite (NaN or inf) before play step")
    assert not log.exists()


def test_the_load_time_probe_leaves_the_generators_as_they_were(real):
    """Opening a policy builds networks to probe its actions; a fixed-seed evaluation after it
    draws what it drew before the probe existed."""
    from racon_warp.learning.policy import load_policy

    torch.manual_seed(7)
    before = torch.get_rng_state()
    load_policy(real["ckpt"])
    assert torch.equal(torch.get_rng_state(), before)


def test_eval_and_play_refuse_an_absurd_checkpoint_before_building_a_world(real, tmp_path, capsys, monkeypatch):
    """The same single load guards every command: eval and play refuse the 160 GB network in one
    line before any world exists."""
    from racon_warp.sim import world as world_module

    path = edited(real, tmp_path, _config("controller.hidden_dims", [200000, 200000]))
    monkeypatch.setattr(world_module.CharacterWorld, "__init__", lambda *a, **k: pytest.fail("a world was built"))
    for command in (
        ["eval", path, "--num-envs", "2", "--seconds", "0.5", "--db", real["db"], "--quiet"],
        ["play", path, "--headless", "--script", real["script"], "--db", real["db"]],
    ):
        code, err = run(capsys, *command)
        assert_one_error(
            code,
            err,
            f"{path}: key 'config': setting 'hidden_dims'[0] must be a size in [1, 8192] units (MAX_NETWORK_WIDTH), got 200000",
        )


def test_a_rollout_that_would_not_fit_is_refused_before_its_storage_is_made(real, monkeypatch):
    """Steps within MAX_STEPS_PER_ITERATION times the environments can still exceed the
    machine: refused naming the setting, before rsl-rl's storage allocates it."""
    from racon_warp import limits
    from racon_warp.errors import RaconError
    from racon_warp.learning import trainer as trainer_module
    from racon_warp.learning.configs import get_config
    from racon_warp.motion.database import MotionDatabase
    from racon_warp.task.env import RaconEnv

    cfg = get_config("racon").replace(steps_per_iteration=14 * 256)
    env = RaconEnv(cfg.env, {"locomotion": MotionDatabase.load(real["db"])}, 2)
    monkeypatch.setattr(limits, "available_memory", lambda: 8 << 20)  # 8 MiB left
    monkeypatch.setattr(trainer_module, "RolloutStorage", lambda *a, **k: pytest.fail("the storage was made"))
    with pytest.raises(
        RaconError,
        match=r"TrainConfig.steps_per_iteration 3584 x 2 environments: the rollout storage would take \d+ MiB, more than the 4 MiB this machine can give it",
    ):
        trainer_of(cfg, env)
