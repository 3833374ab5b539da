"""The characters' reference clips in RACon (paper section 2.1, Fig. 3): retrieval events and stepping.

Every retrieval event, each of N characters forms a raw query q from its state and goal
(:func:`racon_warp.motion.features.retrieval_features`, the function that built the keys), the
retriever's weights reshape it (Q = w * q on normalised features by default), and the nearest key
in that character's current database selects the next clip. The clip is stitched onto the
character: rotated about z and shifted horizontally so its first frame has the character's yaw and
horizontal position (its height is kept). Between events the reference steps along the clip.

Reference views (torch, zero copy, world frame), each with a leading axis of 3 frame offsets:
index 0 is s_retr(t) (the clip frame aligned with the character), 1 is s_retr(t+1) (what the
controller tracks) and 2 is s~(t+2) (the discriminator's retrieval-augmented term):

- ``ref_root_pos`` (3, N, 3) [m]; ``ref_root_rot`` (3, N, 4) xyzw
- ``ref_root_lin_vel`` (3, N, 3) [m/s]; ``ref_root_ang_vel`` (3, N, 3) [rad/s]
- ``ref_dofs`` (3, N, 28) [rad]; ``ref_dof_vel`` (3, N, 28) [rad/s]; ``ref_body_pos`` (3, N, 15, 3) [m]; ``ref_body_rot`` (3, N, 15, 4)
- ``clip`` (N,) global clip index, ``database`` (N,) database index, ``phase`` (N,) frame of
  s_retr(t) within the clip (it stops at ``clip_frames - 2``: a consumed clip holds its last frames
  until the next retrieval, which the caller schedules)
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import torch
import warp as wp

from ..errors import RaconError, UnknownNameError
from ..motion.database import KEY_STD_FLOOR, MotionDatabase
from ..snapshot import arrays_state, check_arrays_state, first_out_of_range, load_arrays_state
from . import clip_kernels, kernels
from .knn import METRICS, NearestClip
from .table import FrameTable, clip_travel, table_layout

log = logging.getLogger(__name__)


class ReferenceClips:
    """Batched clip retrieval, stitching and stepping for ``num_envs`` characters."""

    def __init__(
        self, databases: Mapping[str, MotionDatabase], num_envs: int, device: str = "cpu", metric: str = "literal",
        key_stats: tuple[np.ndarray, np.ndarray] | None = None,
    ):  # fmt: skip
        """``key_stats``: (mean, std) (D,) of the feature normalisation; None: computed from these
        databases. Pass a checkpoint's statistics so that its learned weights keep their meaning."""
        if not databases:
            raise RaconError("ReferenceClips needs at least one database")
        if metric not in METRICS:
            raise RaconError(f"metric must be one of {', '.join(METRICS)}, got {metric!r}")
        if num_envs <= 0:
            raise RaconError(f"num_envs must be > 0, got {num_envs}")
        self.num_envs = num_envs
        self.device = wp.get_device(device)
        self.metric = METRICS[metric]
        first = next(iter(databases.values()))
        for name, db in databases.items():
            if db.feature_names != first.feature_names or db.clip_frames != first.clip_frames:
                raise RaconError(
                    f"database {name!r} has feature layout {db.feature_names} / {db.clip_frames}-frame clips, unlike {first.name!r}"
                )
        self.clip_frames = first.clip_frames
        self.feat_dim = first.key_dim
        # Normalisation is fixed at construction so that weights learned on these databases keep
        # their meaning when a plug-in database is added later.
        if key_stats is None:
            all_keys = np.concatenate([db.keys for db in databases.values()])
            key_stats = (all_keys.mean(axis=0), all_keys.std(axis=0))
        mean, std = (np.asarray(x, dtype=np.float32) for x in key_stats)
        if (
            mean.shape != (self.feat_dim,)
            or std.shape != (self.feat_dim,)
            or not (np.all(np.isfinite(mean)) and np.all(np.isfinite(std)))
        ):
            raise RaconError(
                f"retrieval statistics must be finite vectors of {self.feat_dim} features, got shapes {mean.shape}, {std.shape}"
            )
        self.key_mean = mean
        self.key_std = np.maximum(std, KEY_STD_FLOOR)
        self._databases: dict[str, MotionDatabase] = dict(databases)
        self._nearest = NearestClip(num_envs, self.feat_dim, self.device, metric)
        self._upload()

        n, d, dev = num_envs, self.feat_dim, self.device
        z = lambda shape, dtype=wp.int32: wp.zeros(shape, dtype=dtype, device=dev)  # noqa: E731
        self._env_db = z(n)
        self._pending_db = z(n)
        align = self._align = clip_kernels.ClipAlignment()
        align.clip, align.phase = z(n), z(n)
        align.yaw = wp.array(np.tile([0.0, 0.0, 0.0, 1.0], (n, 1)).astype(np.float32), dtype=wp.quat, device=dev)
        align.offset, align.origin = z(n, wp.vec3), z(n, wp.vec3)
        self._active = z(n)
        self._query_n = z((n, d), float)
        self._weights_c = z((n, d), float)
        self._best = self._nearest.best
        self._best.zero_()
        nb, nd = first.body_pos.shape[1], first.dofs.shape[1]
        ref = self._ref = clip_kernels.ReferenceFrames()
        ref.root_pos, ref.root_rot = z((3, n), wp.vec3), z((3, n), wp.quat)
        ref.root_lin_vel, ref.root_ang_vel = z((3, n), wp.vec3), z((3, n), wp.vec3)
        ref.dofs, ref.dof_vel = z((3, n, nd), float), z((3, n, nd), float)
        ref.body_pos, ref.body_rot = z((3, n, nb), wp.vec3), z((3, n, nb), wp.quat)
        t = wp.to_torch
        self.ref_root_pos, self.ref_root_rot = t(ref.root_pos), t(ref.root_rot)
        self.ref_root_lin_vel, self.ref_root_ang_vel = t(ref.root_lin_vel), t(ref.root_ang_vel)
        self.ref_dofs, self.ref_dof_vel = t(ref.dofs), t(ref.dof_vel)
        self.ref_body_pos, self.ref_body_rot = t(ref.body_pos), t(ref.body_rot)
        self.clip, self.database, self.phase = t(align.clip), t(self._env_db), t(align.phase)

    # -- database table -------------------------------------------------------------------
    @property
    def database_names(self) -> tuple[str, ...]:
        return tuple(self._databases)

    @property
    def databases(self) -> tuple[MotionDatabase, ...]:
        """Every loaded database, in table order (training databases, then plug-ins)."""
        return tuple(self._databases.values())

    def _upload(self) -> None:
        dbs = list(self._databases.values())
        dev = self.device
        clip_start, db_key_start, key_counts = (a.astype(np.int32) for a in table_layout(dbs))
        keys = (np.concatenate([db.keys for db in dbs]) - self.key_mean) / self.key_std
        cat = lambda name: np.ascontiguousarray(np.concatenate([getattr(db, name) for db in dbs]).astype(np.float32))  # noqa: E731
        self._keys = wp.array(keys.astype(np.float32), dtype=float, device=dev)
        self._nearest.prepare_keys(self._keys)
        self._db_key_start = wp.array(db_key_start, dtype=wp.int32, device=dev)
        self._db_key_count = wp.array(key_counts, dtype=wp.int32, device=dev)
        table = self._frames = clip_kernels.MotionFrames()
        table.clip_start = wp.array(clip_start, dtype=wp.int32, device=dev)
        table.root_pos = wp.array(cat("root_pos"), dtype=wp.vec3, device=dev)
        table.root_rot = wp.array(cat("root_rot"), dtype=wp.quat, device=dev)
        table.root_lin_vel = wp.array(cat("root_lin_vel"), dtype=wp.vec3, device=dev)
        table.root_ang_vel = wp.array(cat("root_ang_vel"), dtype=wp.vec3, device=dev)
        table.dofs = wp.array(cat("dofs"), dtype=float, device=dev)
        table.dof_vel = wp.array(cat("dof_vel"), dtype=float, device=dev)
        table.body_pos = wp.array(cat("body_pos"), dtype=wp.vec3, device=dev)
        table.body_rot = wp.array(cat("body_rot"), dtype=wp.quat, device=dev)
        self._mean = wp.array(self.key_mean, dtype=float, device=dev)
        self._inv_std = wp.array((1.0 / self.key_std).astype(np.float32), dtype=float, device=dev)
        self.clip_labels = np.concatenate([db.clip_labels for db in dbs])
        """Label of every clip in the table, by global clip index (host, for logging)."""
        self.clip_database = np.repeat(np.arange(len(dbs)), key_counts)
        t = wp.to_torch
        clip_speed, clip_angle = clip_travel(dbs, wp.device_to_torch(dev))
        self.table = FrameTable(
            frames={
                "root_pos": t(table.root_pos), "root_rot": t(table.root_rot), "root_lin_vel": t(table.root_lin_vel),
                "root_ang_vel": t(table.root_ang_vel), "dofs": t(table.dofs), "dof_vel": t(table.dof_vel), "body_pos": t(table.body_pos),
            },
            clip_start=t(table.clip_start).long(), db_clip_offset=t(self._db_key_start).long(), db_clip_count=t(self._db_key_count).long(),
            clip_speed=clip_speed, clip_angle=clip_angle,
        )  # fmt: skip
        """Zero-copy torch views of the motion table (rebuilt when a database is added)."""
        self.database_hands = torch.as_tensor(
            [db.contacts == "hands" for db in dbs], dtype=torch.int32, device=wp.device_to_torch(dev)
        )
        """(num_databases,) int32, 1 where the database's contact rule lets hands touch the ground."""

    def add_database(self, name: str, db: MotionDatabase) -> None:
        """Load another (plug-in) database into the table. Re-uploads the table: capture graphs
        again afterwards."""
        if name in self._databases:
            raise RaconError(f"database {name!r} is already loaded")
        if db.feature_names != next(iter(self._databases.values())).feature_names:
            raise RaconError(f"database {name!r} has another feature layout: {db.feature_names}")
        self._databases[name] = db
        self._upload()
        log.info("added database %r (%d clips)", name, db.num_clips)

    def database_index(self, name_or_path: str | Path) -> int:
        """Index of a loaded database (by its name, or by a reference whose key is loaded); any
        other reference (:class:`~racon_warp.motion.registry.DatabaseRef`) is loaded as a plug-in."""
        from ..motion.registry import DatabaseRef

        if str(name_or_path) in self._databases:
            return self.database_names.index(str(name_or_path))
        try:
            ref = DatabaseRef.parse(name_or_path)
        except UnknownNameError:
            raise UnknownNameError(
                f"database {str(name_or_path)!r} is not loaded ({', '.join(self.database_names)}) and is not a name, .npz file or folder"
            ) from None
        if ref.key not in self._databases:
            self.add_database(ref.key, ref.load())
        return self.database_names.index(ref.key)

    def set_pending_databases(self, index: torch.Tensor) -> None:
        """From their next retrieval on, environment i searches database ``index[i]`` ((N,) int)."""
        if index.shape != (self.num_envs,):
            raise ValueError(f"database index must have shape ({self.num_envs},), got {tuple(index.shape)}")
        wp.to_torch(self._pending_db).copy_(index.to(dtype=torch.int32))

    # -- events ---------------------------------------------------------------------------
    def _wp(self, x: torch.Tensor, dtype, name: str, shape: tuple):
        if tuple(x.shape) != shape:
            raise ValueError(f"{name} must have shape {shape}, got {tuple(x.shape)}")
        return wp.from_torch(
            x.to(
                device=wp.device_to_torch(self.device), dtype=torch.float32 if dtype is not wp.int32 else torch.int32
            ).contiguous(),
            dtype=dtype,
        )

    def retrieve(
        self,
        query: torch.Tensor,
        weights: torch.Tensor,
        mask: torch.Tensor,
        root_pos: torch.Tensor,
        root_rot: torch.Tensor,
    ) -> None:
        """Retrieve and stitch where ``mask`` (N,) is set.

        query (N, D) raw features of the characters (same layout as the keys); weights (N, D)
        from the retriever, clamped to [1e-3, 1e3] (NaN -> 1e-3); root_pos (N, 3) [m] and
        root_rot (N, 4) xyzw of the characters, world frame. No host synchronisation.
        """
        n, d = self.num_envs, self.feat_dim
        q = self._wp(query, wp.float32, "query", (n, d))
        w = self._wp(weights, wp.float32, "weights", (n, d))
        wp.copy(self._active, self._wp(mask, wp.int32, "mask", (n,)))
        dev = self.device
        wp.launch(
            clip_kernels.apply_pending_database_kernel,
            dim=n,
            inputs=[self._active, self._pending_db, self._env_db],
            device=dev,
        )
        wp.launch(
            kernels.normalize_query_kernel,
            dim=(n, d),
            inputs=[q, w, self._mean, self._inv_std, self.metric],
            outputs=[self._query_n, self._weights_c],
            device=dev,
        )
        self._nearest.search_weighted(
            self._query_n,
            self._weights_c,
            self._keys,
            self._env_db,
            self._db_key_start,
            self._db_key_count,
            self._active,
        )
        self._stitch(root_pos, root_rot)
        self._reference_frames()

    def _stitch(self, root_pos: torch.Tensor, root_rot: torch.Tensor) -> None:
        """Start clip ``_best`` where ``_active``, aligned to the characters."""
        n = self.num_envs
        pos, rot = self._wp(root_pos, wp.vec3, "root_pos", (n, 3)), self._wp(root_rot, wp.quat, "root_rot", (n, 4))
        wp.launch(
            clip_kernels.stitch_kernel,
            dim=n,
            inputs=[self._active, self._best, pos, rot, self._frames, self._align],
            device=self.device,
        )

    def start_clips(
        self,
        mask: torch.Tensor,
        database: torch.Tensor,
        clip: torch.Tensor,
        root_pos: torch.Tensor,
        root_rot: torch.Tensor,
    ) -> None:
        """Start given clips (no search) where ``mask`` is set, e.g. at a reference-state reset.

        database (N,) database index and clip (N,) clip index within it; the clip is stitched to
        root_pos (N, 3) / root_rot (N, 4) like a retrieved one, and the environment's current and
        pending database become ``database``. The reference views are refreshed for everyone.
        """
        dev = wp.device_to_torch(self.device)
        on = mask.to(device=dev).bool()
        db = database.to(device=dev, dtype=torch.int32)
        env_db, pending = wp.to_torch(self._env_db), wp.to_torch(self._pending_db)
        env_db.copy_(torch.where(on, db, env_db))
        pending.copy_(torch.where(on, db, pending))
        start = wp.to_torch(self._db_key_start)[db.long()]
        wp.to_torch(self._best).copy_(
            torch.where(on, start + clip.to(device=dev, dtype=torch.int32), wp.to_torch(self._best))
        )
        wp.copy(self._active, wp.from_torch(on.to(torch.int32)))
        self._stitch(root_pos, root_rot)
        self._reference_frames()

    def step(self, refresh: bool = True) -> None:
        """Advance every clip one control step (a consumed clip holds its last frames: the caller
        schedules retrievals, every ``clip_frames - 1`` steps in training) and refresh the
        reference views (``refresh=False``: leave that to a :meth:`start_clips` or
        :meth:`retrieve` that follows in the same step, which refresh them for everyone)."""
        wp.launch(
            clip_kernels.advance_kernel,
            dim=self.num_envs,
            inputs=[self.clip_frames - 2, self._align.phase],
            device=self.device,
        )
        if refresh:
            self._reference_frames()

    def _reference_frames(self) -> None:
        wp.launch(
            clip_kernels.reference_frames_kernel,
            dim=(3, self.num_envs),
            inputs=[self._frames, self._align, self._ref],
            device=self.device,
        )

    def check_faults(self) -> None:
        """Raise :class:`~racon_warp.retrieval.knn.RetrievalFault` if a search since the last
        call hit an empty database range (reads one device flag: call once per iteration)."""
        self._nearest.check_faults()

    def _state_arrays(self) -> dict:
        return {
            "env_db": self._env_db, "pending_db": self._pending_db, "env_clip": self._align.clip, "env_phase": self._align.phase,
            "align_yaw": self._align.yaw, "align_offset": self._align.offset, "align_origin": self._align.origin,
        }  # fmt: skip

    def state_dict(self) -> dict[str, torch.Tensor]:
        """Each environment's database, clip, phase and alignment (the reference follows from them)."""
        return arrays_state(self._state_arrays())

    def check_state_dict(self, state, what: str = "retrieval") -> None:
        """``ValueError`` naming the key unless ``state`` (of a file) fits the databases in force
        now: every array in this environment's shape and dtype, every database index one of
        theirs, every clip inside its environment's database, every phase inside its clip (the
        kernels index the motion table with them)."""
        check_arrays_state(self._state_arrays(), state, what)
        names = self.database_names
        for key in ("env_db", "pending_db"):
            i = first_out_of_range(state[key], 0, len(names))
            if i is not None:
                raise RaconError(
                    f"key '{what}.{key}': environment {i} holds database {int(state[key][i])}; this run has {len(names)} ({', '.join(names)})"
                )
        db = state["env_db"].long().cpu()
        start, count = self.table.db_clip_offset.cpu()[db], self.table.db_clip_count.cpu()[db]
        i = first_out_of_range(state["env_clip"], start, start + count)
        if i is not None:
            d = int(db[i])
            raise RaconError(
                f"key '{what}.env_clip': environment {i} holds clip {int(state['env_clip'][i])}, outside its database {d} "
                f"({names[d]}: clips {int(start[i])} to {int(start[i] + count[i]) - 1})"
            )
        i = first_out_of_range(state["env_phase"], 0, self.clip_frames - 1)
        if i is not None:
            raise RaconError(
                f"key '{what}.env_phase': environment {i} holds frame {int(state['env_phase'][i])}, outside its clip's 0 to {self.clip_frames - 2}"
            )

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        self.check_state_dict(state)
        load_arrays_state(self._state_arrays(), state, "retrieval")
        self._reference_frames()
