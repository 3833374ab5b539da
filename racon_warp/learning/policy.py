"""A checkpoint, opened once: the one way train (``--resume``, ``--init-from``), eval, play,
export and ``export policy`` read one.

:func:`open_checkpoint` takes a checkpoint file or a run folder (its newest checkpoint by name),
reads it once and checks it (:func:`~.checkpoint.load_checkpoint`: version, keys, types,
finiteness, skeleton) and its configuration; everything after takes the
:class:`TrainedPolicy` it returns. :func:`load_policy` opens one to play, and
:meth:`TrainedPolicy.open` builds the environment and the learners from what was read
(:func:`~.learners.open_run`) and returns a :class:`~.player.Player`, on the databases asked for (:class:`~racon_warp.motion.registry.DatabaseRef`:
a registry name, a database ``.npz`` or a folder of motion files) or the ones it was trained on.
Every check happens in :func:`load_policy` and at the start of :meth:`~TrainedPolicy.open`,
before any world is built.
"""

from __future__ import annotations

import logging
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import torch

from ..fileio.files import atomic_write
from ..fileio.marks import MARK, MARK_KEY
from ..motion.registry import DatabaseRef, resolve_databases, training_database_refs
from ..task.config import DatabaseConfig
from .checkpoint import CheckpointError, check_network_sizes, checkpoint_file, load_checkpoint, retrieval_stats
from .configs import TrainConfig
from .learners import load_networks, load_strictly, make_actor

POLICY_NETWORKS = ("controller", "retriever")
"""The networks :func:`export_policies` writes, where a checkpoint has them."""


@dataclass(frozen=True)
class TrainedPolicy:
    """A checkpoint read and checked (:func:`open_checkpoint`); nothing built yet."""

    path: Path
    """The checkpoint file (a run folder's newest, where a folder was given)."""
    checkpoint: dict
    """What :func:`~.checkpoint.load_checkpoint` returned (the current layout, checked)."""
    config: TrainConfig
    """The run's configuration, as trained."""

    @property
    def iteration(self) -> int:
        return int(self.checkpoint["iteration"])

    @property
    def database_keys(self) -> list[str]:
        """The names the training databases are known by (the checkpoint's ``databases``)."""
        return list(self.checkpoint["databases"])

    def training_databases(self) -> list[DatabaseRef]:
        """The databases it was trained on, found on this machine (see
        :func:`~racon_warp.motion.registry.training_database_refs`)."""
        return training_database_refs(self.config.env.databases.names, str(self.path))

    def networks(self) -> dict[str, str]:
        """{network: the name it is exported as} of the policy networks this checkpoint holds
        (of :data:`POLICY_NETWORKS`): with skills (ASE) the retriever slot holds the steering
        policy, exported as ``steering``."""
        stems = {"controller": "controller", "retriever": "steering" if self.config.skills is not None else "retriever"}
        return {name: stems[name] for name in POLICY_NETWORKS if self.checkpoint.get(name) is not None}

    def open(
        self,
        num_envs: int,
        device: str = "cpu",
        databases: Sequence[str | Path | DatabaseRef] | None = None,
        seed: int = 0,
    ):
        """A :class:`~.player.Player` ready to step deterministically (``play_step``) with ``num_envs`` characters on ``device``: the checkpoint's configuration, retrieval
        statistics and weights; episodes start at zero, without random offsets or early
        termination on the reference (falls and time-outs only). ``databases``: what to load
        (default: :meth:`training_databases`); plug-ins beyond the training databases join the
        retrieval table."""
        from .learners import open_run
        from .player import Player

        refs = list(databases) if databases else self.training_databases()
        dbs = resolve_databases(refs)
        config = self.config.with_env(
            randomize_episode_start=False, reference_termination_m=0.0, databases=DatabaseConfig(names=tuple(dbs))
        ).replace(seed=seed)
        env, learners = open_run(config, num_envs, device, databases=dbs, key_stats=retrieval_stats(self.checkpoint))
        load_networks(learners, self.checkpoint, str(self.path))
        return Player(learners, env, iteration=self.iteration, source=str(self.path))


def open_checkpoint(path: str | Path, expect_config: str | None = None) -> TrainedPolicy:
    """Read and check the checkpoint ``path`` (a file, or a run folder: its newest by name,
    :func:`~.checkpoint.checkpoint_file`) once; with ``expect_config``, a checkpoint of another
    configuration is refused, and so is one whose configuration declares networks far larger
    than the weights it stores (:func:`~.checkpoint.check_network_sizes`, before any is built).
    Raises :class:`~.checkpoint.CheckpointError` (or ``FileNotFoundError``) naming the file for
    anything that is not a loadable checkpoint of ours."""
    path = checkpoint_file(path)
    ckpt = load_checkpoint(path, expect_config)
    policy = TrainedPolicy(path=path, checkpoint=ckpt, config=TrainConfig.from_dict(ckpt["config"]))
    check_network_sizes(ckpt, policy.config, str(path))
    return policy


def load_policy(path: str | Path) -> TrainedPolicy:
    """A trained policy to play, evaluate or export: :func:`open_checkpoint` of ``path``, whose
    actors are then tried (:func:`check_actions_finite`): a policy that acts NaN is refused here,
    naming the file, before any world is built."""
    policy = open_checkpoint(path)
    with torch.random.fork_rng(
        devices=[]
    ):  # the probe's networks draw their initial weights: the caller's generator stays as it was
        check_actions_finite(policy_actors(policy), policy.checkpoint, str(policy.path))
    return policy


PROBE_SPREADS = (0.0, 1.0, -1.0, 3.0, -3.0)
"""Observations a loaded policy is tried on, in its normaliser's standard deviations from the
mean it saw in training: the typical observation and the edges of what it met."""


def check_actions_finite(actors: dict, ckpt: dict, where: str) -> None:
    """:class:`~.checkpoint.CheckpointError` naming ``where`` when an actor's mean action is
    NaN or infinite for an observation of :data:`PROBE_SPREADS`: weights that are each finite
    in float32 (3e38) can still overflow in a layer's sum, so the checkpoint's checks of its
    values do not prove its actions finite."""
    for name, actor in actors.items():
        dim = ckpt["obs_dims"][name]
        state = ckpt[name]["actor_state_dict"]
        mean, std = (state.get(f"obs_normalizer.{k}") for k in ("_mean", "_std"))
        mean = mean.reshape(-1) if isinstance(mean, torch.Tensor) and mean.numel() == dim else torch.zeros(dim)
        std = std.reshape(-1) if isinstance(std, torch.Tensor) and std.numel() == dim else torch.ones(dim)
        obs = torch.stack([mean + k * std for k in PROBE_SPREADS]).float()
        with torch.inference_mode():
            actions = actor.as_jit()(obs)
        if not bool(torch.isfinite(actions).all()):
            raise CheckpointError(
                f"{where}: the {name}'s actions are not finite (NaN or inf) on observations near its normaliser's mean; the policy is refused"
            )


def policy_actors(policy: TrainedPolicy) -> dict:
    """{network: its deterministic actor, weights loaded, in eval mode} of :meth:`TrainedPolicy.networks`."""
    from tensordict import TensorDict

    ckpt, cfg = policy.checkpoint, policy.config
    actors = {}
    for name in policy.networks():
        obs = TensorDict({"policy": torch.zeros(1, ckpt["obs_dims"][name])}, batch_size=[1])
        actor = actors[name] = make_actor(obs, ckpt["action_dims"][name], getattr(cfg, name))
        state = ckpt[name]["actor_state_dict"]
        load_strictly(lambda actor=actor, state=state: actor.load_state_dict(state), str(policy.path), name)
        actor.eval()
    return actors


def policy_files(policy: TrainedPolicy, onnx: bool = True) -> list[str]:
    """The file names :func:`export_policies` writes for ``policy`` (checked before writing)."""
    return [f"{stem}{suffix}" for stem in policy.networks().values() for suffix in (".pt", ".onnx")[: 2 if onnx else 1]]


def export_policies(policy: TrainedPolicy, out_dir: str | Path, onnx: bool = True) -> list[Path]:
    """TorchScript (and ONNX) of the deterministic controller and retriever of a trained policy.

    Inputs are the flat observation vectors of :class:`~racon_warp.task.env.RaconEnv`
    (``controller_obs`` / ``retriever_obs``); outputs are actions of the checkpoint's
    ``action_dims`` (controller: one PD-target action per DoF; retriever: one log-weight per
    retrieval feature). With skills (ASE) the controller's last ``latent_dim`` inputs are the
    latent z, and the retriever slot's network is written as ``steering.pt`` / ``.onnx``: its
    actions, scaled to unit length, are that latent. Writes :func:`policy_files` into ``out_dir``.
    """
    actors = policy_actors(policy)
    stems = policy.networks()
    out_dir = Path(out_dir)  # made once every network has loaded: a bad checkpoint leaves nothing behind
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for name, actor in actors.items():
        path = out_dir / f"{stems[name]}.pt"
        with warnings.catch_warnings():
            # torch 2.13 marks torch.jit.script deprecated, but TorchScript is still what libtorch
            # (C++) loads and what rsl-rl's as_jit() model is written for; torch.export has no
            # drop-in file format for it yet.
            warnings.filterwarnings(
                "ignore", message=r"`torch\.jit\.(script|save)` is deprecated", category=DeprecationWarning
            )
            scripted = torch.jit.script(actor.as_jit())
            # the mark as an extra file of the archive (``extra/written_by``), read by no loader
            atomic_write(path, lambda f, scripted=scripted: torch.jit.save(scripted, f, _extra_files={MARK_KEY: MARK}))
        written.append(path)
        if onnx:
            written.append(_export_onnx(actor, out_dir / f"{stems[name]}.onnx"))
    return written


def _export_onnx(actor, path: Path) -> Path:
    """One self-contained ONNX file (no ``.onnx.data`` beside it) with a free batch size and
    racon's mark in its metadata (``written_by``), written atomically."""
    model = actor.as_onnx(verbose=False)
    model.eval()
    onnx_log = logging.getLogger("torch.onnx")
    level = onnx_log.level
    # The exporter logs a warning per torchvision operator it cannot register when torchvision
    # is absent; an MLP uses none of them.
    onnx_log.setLevel(logging.ERROR)
    with warnings.catch_warnings():
        # Raised inside torch's own exporter (its pytree use), not by our call.
        warnings.filterwarnings(
            "ignore", message=r"`isinstance\(treespec, LeafSpec\)` is deprecated", category=FutureWarning
        )
        try:
            program = torch.onnx.export(
                model, model.get_dummy_inputs(), input_names=model.input_names, output_names=model.output_names,
                dynamo=True, dynamic_shapes=({0: torch.export.Dim("batch")},), verbose=False,
            )  # fmt: skip
        finally:
            onnx_log.setLevel(level)
    proto = program.model_proto  # the weights inline: one file
    proto.metadata_props.add(key=MARK_KEY, value=MARK)
    return atomic_write(path, lambda f: f.write(proto.SerializeToString()))
