"""The configuration tree: round trips, error paths, named retrieval weights, CLI flags, and the
refusal of checkpoints of other versions."""

import argparse
import json

import pytest
import torch

from racon_warp.learning.checkpoint import CHECKPOINT_VERSION, CheckpointError, load_checkpoint
from racon_warp.learning.configs import (
    CONFIGS,
    PPOConfig,
    TrainConfig,
    apply_overrides,
    from_dict,
    get_config,
)
from racon_warp.motion.features import FEATURE_NAMES
from racon_warp.sim.world import WorldConfig
from racon_warp.task.config import DatabaseConfig, RetrievalConfig

from ..cli.test_user_errors import fake_checkpoint
from ..conftest import trainer_of


@pytest.mark.parametrize("name", list(CONFIGS))
def test_every_named_config_round_trips(name):
    """to_dict -> from_dict is the identity, also through JSON (lists for tuples), and what a
    checkpoint stores is plain data without the training machine's paths."""
    config = CONFIGS[name]
    assert TrainConfig.from_dict(config.to_dict()) == config
    again = TrainConfig.from_dict(json.loads(json.dumps(config.to_dict())))
    assert (
        again == config
        and isinstance(again.controller.hidden_dims, tuple)
        and isinstance(again.env.commands.speed_range, tuple)
    )
    assert config.to_dict()["env"]["world"]["asset"] is None


def test_from_dict_fills_defaults_and_keeps_optional_parts_off():
    config = TrainConfig.from_dict({"name": "x", "discriminator": None, "env": {"world": {"substeps": 8}}})
    assert (
        config.discriminator is None
        and config.env.world == WorldConfig(substeps=8)
        and config.controller == PPOConfig()
    )
    assert TrainConfig.from_dict({"discriminator": {"history": 2}}).discriminator.history == 2


@pytest.mark.parametrize(
    "data, error, match",
    [
        (
            {"controller": {"lr": 1e-4}},
            ValueError,
            r"unknown configuration key 'controller\.lr'; PPOConfig has hidden_dims, ",
        ),
        ({"env": {"world": {"substeps": 4, "num_envs": 8}}}, ValueError, r"'env\.world\.num_envs'"),
        ({"batch": 1, "epochs": 2}, ValueError, r"unknown configuration keys 'batch', 'epochs'"),
        ({"env": {"world": {"substeps": "4"}}}, TypeError, r"'env\.world\.substeps' must be int, got '4' \(str\)"),
        ({"env": {"world": {"substeps": True}}}, TypeError, r"'env\.world\.substeps' must be int, got True"),
        ({"retriever": {"hidden_dims": [512, "x"]}}, TypeError, r"'retriever\.hidden_dims\[1\]' must be int"),
        (
            {"env": {"commands": {"speed_range": [0.0, 1.0, 2.0]}}},
            TypeError,
            r"'env\.commands\.speed_range' must have 2 entries, got 3",
        ),
        (
            {"env": {"retrieval": {"fixed_weights": {"head_z": "2"}}}},
            TypeError,
            r"'env\.retrieval\.fixed_weights\.head_z' must be float",
        ),
        ({"env": {"rewards": 3}}, TypeError, r"'env\.rewards' must be a mapping of RewardConfig fields"),
        # JSON admits an integer of any length: one beyond float's range is refused, briefly
        (
            {"env": {"world": {"min_root_height": 10**400}}},
            ValueError,
            r"'env\.world\.min_root_height' must be a float, got a 401-digit integer$",
        ),
    ],
)
def test_from_dict_errors_name_the_full_key_path(data, error, match):
    with pytest.raises(error, match=match):
        from_dict(TrainConfig, data)


def test_fixed_weights_by_feature_name():
    """Named features take their weight, the others 1, in the order of FEATURE_NAMES; DReCon's
    hand-set weights are the ones its motion matching has always used."""
    w = RetrievalConfig(fixed_weights={"head_z": 2.0, "root_vel_x": 0.5}).weight_vector()
    assert len(w) == len(FEATURE_NAMES) == 21
    assert (
        w[FEATURE_NAMES.index("head_z")] == 2.0 and w[FEATURE_NAMES.index("root_vel_x")] == 0.5 and sum(w) == 19 + 2.5
    )
    assert RetrievalConfig().weight_vector() == (1.0,) * 21
    drecon = (2.0, 2.0, 1.0, 3.0, 3.0) + (0.5,) * 6 + (1.5,) * 6 + (0.5,) * 3 + (1.0,)
    assert get_config("drecon").env.retrieval.weight_vector() == drecon


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (
            dict(fixed_weights={"head_w": 2.0, "head_z": 1.0}),
            r"unknown features \['head_w'\]; the features are root_vel_x, ",
        ),
        (dict(fixed_weights={"head_z": 0.0}), r"fixed_weights must be finite numbers > 0, got \{'head_z': 0.0\}"),
        (dict(fixed_weights={"head_z": float("nan")}), r"finite numbers > 0"),
        (dict(metric="cosine"), r"RetrievalConfig\.metric must be one of literal, weighted, got 'cosine'"),
    ],
)
def test_retrieval_config_rejects_bad_values(kwargs, match):
    with pytest.raises(ValueError, match=match):
        RetrievalConfig(**kwargs)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(names=()), "at least one database"),
        (dict(weights=(1.0,)), r"one weight >= 0 per database \(2\)"),
        (dict(weights=(0.0, 0.0)), "positive sum"),
    ],
)
def test_database_config_rejects_bad_values(kwargs, match):
    with pytest.raises(ValueError, match=match):
        DatabaseConfig(**kwargs)


def test_overrides_apply_in_order_and_name_the_culprit():
    config = apply_overrides(
        get_config("racon"),
        ["controller.learning_rate=1e-4", "controller.hidden_dims=[512, 256]", "env.retrieval.metric=weighted",
         "env.retrieval.fixed_weights.head_z=2", "env.world.substeps=8", "env.world.substeps=6", "discriminator=null"],
    )  # fmt: skip
    assert config.controller.learning_rate == 1e-4 and config.controller.hidden_dims == (512, 256)
    assert config.retriever == PPOConfig() and config.env.retrieval == RetrievalConfig(
        metric="weighted", fixed_weights={"head_z": 2.0}
    )
    assert config.env.world.substeps == 6 and config.discriminator is None
    with pytest.raises(ValueError, match=r"override 'controller\.lr=1': unknown configuration key 'controller\.lr'"):
        apply_overrides(config, ["env.world.substeps=4", "controller.lr=1"])
    with pytest.raises(
        ValueError, match=r"override 'discriminator\.history': 'discriminator' is None in configuration 'drecon'"
    ):
        apply_overrides(get_config("drecon"), ["discriminator.history=2"])
    with pytest.raises(
        ValueError, match=r"override 'env\.world\.substeps=0': WorldConfig\.substeps must be > 0, got 0"
    ):
        apply_overrides(config, ["env.world.substeps=0"])
    with pytest.raises(ValueError, match=r"override 'substeps' must be KEY=VALUE"):
        apply_overrides(config, ["substeps"])
    with pytest.raises(ValueError, match=r"override 'name\.x': 'name' is not a configuration group"):
        apply_overrides(config, ["name.x=1"])


@pytest.mark.parametrize("version", [2, 3, CHECKPOINT_VERSION + 1])
def test_a_checkpoint_of_another_version_is_refused_in_one_line(version, tmp_path):
    """Only the current layout is read (the converters of versions 2 and 3 are gone with the last
    files of those versions); any other version is one error naming the file and both versions."""
    torch.save(fake_checkpoint(version=version), tmp_path / "old.pt")
    with pytest.raises(
        CheckpointError,
        match=rf"old\.pt: checkpoint version {version}, this racon_warp reads version {CHECKPOINT_VERSION}$",
    ):
        load_checkpoint(tmp_path / "old.pt")


def train_args(*argv: str) -> argparse.Namespace:
    from racon_warp.cli import build_parser

    return build_parser().parse_args(["train", *argv])


def test_train_flags_parse_into_the_tree():
    from racon_warp.cli.train import config_from_args

    args = train_args(
        "--config", "drecon", "--substeps", "8", "--solver", "xpbd", "--retrieval-metric", "weighted", "--databases", "a.npz", "b.npz",
        "--database-weights", "1", "3", "--steps-per-iteration", "28", "--seed", "5", "--set", "env.world.substeps=6", "--show-config",
    )  # fmt: skip
    config = config_from_args(args)
    assert config.env.world == WorldConfig(substeps=6, solver="xpbd")  # --set comes last
    assert config.env.retrieval == RetrievalConfig(
        metric="weighted", fixed_weights=get_config("drecon").env.retrieval.fixed_weights
    )
    assert config.env.databases == DatabaseConfig(names=("a.npz", "b.npz"), weights=(1.0, 3.0))
    assert config.steps_per_iteration == 28 and config.seed == 5 and config.name == "drecon"
    assert config_from_args(train_args("--config", "amp")) == get_config("amp")


def test_options_are_checked_by_their_type():
    """An enumerated option (racon_warp.options) is refused by the configuration reader, naming
    the key's path and the allowed values, and by the dataclass itself when built directly."""
    from racon_warp.learning.discriminator import DiscriminatorConfig
    from racon_warp.options import Metric, choices
    from racon_warp.retrieval import METRICS

    assert tuple(METRICS) == choices(Metric)
    with pytest.raises(
        ValueError,
        match=r"configuration key 'env\.world\.solver' must be one of mujoco-warp, featherstone, xpbd, got 'physx'",
    ):
        TrainConfig.from_dict({"env": {"world": {"solver": "physx"}}})
    with pytest.raises(ValueError, match=r"configuration key 'controller\.schedule' must be one of adaptive, fixed"):
        TrainConfig.from_dict({"controller": {"schedule": "cosine"}})
    with pytest.raises(ValueError, match=r"DiscriminatorConfig\.loss must be one of lsq, bce, got 'hinge'"):
        DiscriminatorConfig(loss="hinge")
    # activations: every name is one rsl-rl builds, and a name it does not know is refused before any network
    from rsl_rl.utils import resolve_nn_activation

    from racon_warp.options import Activation

    assert all(isinstance(resolve_nn_activation(name), torch.nn.Module) for name in choices(Activation))
    with pytest.raises(ValueError, match=r"configuration key 'retriever\.activation' must be one of elu, selu"):
        TrainConfig.from_dict({"retriever": {"activation": "softsign"}})
    with pytest.raises(ValueError, match=r"DiscriminatorConfig\.activation must be one of elu"):
        DiscriminatorConfig(activation="ReLU6")


def test_train_errors_name_the_flag(capsys):
    from racon_warp.cli import main

    assert main(["train", "--database-weights", "1", "--show-config"]) == 2
    assert "racon: error: --database-weights needs one weight >= 0 per database (2)" in capsys.readouterr().err
    assert main(["train", "--set", "env.retrieval.metric=cosine", "--show-config"]) == 2
    assert (
        "override 'env.retrieval.metric=cosine': configuration key 'env.retrieval.metric' must be one of literal, weighted"
        in capsys.readouterr().err
    )
    assert main(["train", "--iterations", "1"]) == 2
    assert "required: --out" in capsys.readouterr().err
    assert main(["train", "--config", "amp", "--show-config"]) == 0
    assert TrainConfig.from_dict(json.loads(capsys.readouterr().out)) == get_config("amp")


def test_weighted_metric_reaches_the_retrieval_in_training(tmp_path):
    """``--retrieval-metric weighted`` is the metric the training environment's retrieval runs
    and the one its checkpoint records."""
    from racon_warp.cli.train import config_from_args
    from racon_warp.motion import load_motion
    from racon_warp.motion.database import MotionDatabase
    from racon_warp.retrieval import METRICS
    from racon_warp.task.env import RaconEnv

    from ..conftest import motion_file

    config = config_from_args(
        train_args("--config", "racon-fixed-retriever", "--retrieval-metric", "weighted", "--steps-per-iteration", "14")
    )
    walk = MotionDatabase.build(
        "walk", [load_motion(motion_file("deepmimic/humanoid3d_walk.txt")).resampled(30).ground_aligned()]
    )
    env = RaconEnv(config.env, {"walk": walk}, 2)
    assert env.retrieval.metric == METRICS["weighted"] != METRICS["literal"]
    runner = trainer_of(config, env, None)
    assert runner.checkpoints.state(optimizers=False)["retrieval"]["metric"] == "weighted"
