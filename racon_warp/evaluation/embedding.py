"""Motion-window embeddings for FID and MultiModality: deterministic kinematic features.

The paper's supplement, which defines its motion encoder, is not available, so we ship our own:
no trained network, a fixed function of 1 s windows of root and key-body motion that treats
simulated rollouts and motion-capture frames identically (it reads positions and orientations
only; velocities are finite differences inside the window, so the stored velocity conventions of
the simulation and of the database never enter). Yaw and horizontal position are factored out,
so a window's embedding does not depend on where the character is or which way it faces.

Per frame t of a window (heading frame H_t: the pelvis yaw of frame t removed):

- dynamic part (W - 1 samples, from frame t to t + 1):
  root velocity in H_t (forward, lateral, up) [m/s] and yaw rate [rad/s];
- pose part (W samples): pelvis height [m] and the five key bodies (hands, feet, head) relative
  to the pelvis in H_t [m];
- key-body relative speed (W - 1 samples): |d/dt of each key body's position in H_t| [m/s].

The embedding (45 numbers, :data:`WINDOW_FEATURE_NAMES`) is the mean and the standard deviation
over the window of the dynamic and pose parts, and the mean of the key-body relative speeds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from ..character import KEY_BODIES, load_skeleton
from ..constants import CONTROL_HZ
from ..errors import RaconError
from ..motion.database import MotionDatabase
from ..quat_torch import rotate_xy, yaw
from ..rollout.trajectory import Trajectory, first_episode_length

_DYNAMIC = ("root_vel_fwd", "root_vel_lat", "root_vel_up", "yaw_rate")
_POSE = ("root_height",) + tuple(f"{b}_{c}" for b in KEY_BODIES for c in "xyz")
WINDOW_FEATURE_NAMES: tuple[str, ...] = (
    tuple(f"mean_{n}" for n in _DYNAMIC + _POSE)
    + tuple(f"std_{n}" for n in _DYNAMIC + _POSE)
    + tuple(f"mean_speed_{b}" for b in KEY_BODIES)
)
"""Names of the embedding's features, in order (45)."""
WINDOW_DIM = len(WINDOW_FEATURE_NAMES)
WINDOW_CHUNK = 16384
"""Windows embedded per batch (bounds the memory of the gathered frames)."""


@dataclass(frozen=True, kw_only=True)
class WindowConfig:
    """How motion is cut into windows."""

    window_frames: int = 30
    """Frames per window (1 s at 30 Hz)."""
    stride_frames: int = 5
    """Frames between the starts of consecutive windows of a rollout."""
    real_stride_frames: int = 1
    """Frames between window starts in the motion database (every window: small databases such
    as the 2.7 s cartwheel have few)."""
    split_block_s: float = 2.0
    """Real Motion split: each motion is cut into alternating blocks A, B of this length [s]
    (half the motion when shorter than two blocks); a window belongs to the half of the block it
    lies in, windows straddling two blocks to neither."""

    def __post_init__(self):
        if self.window_frames < 3:
            raise RaconError(f"WindowConfig.window_frames must be >= 3, got {self.window_frames}")
        if self.stride_frames < 1 or self.real_stride_frames < 1:
            raise RaconError(
                f"WindowConfig strides must be >= 1, got {self.stride_frames} and {self.real_stride_frames}"
            )
        if not self.split_block_s > 0:
            raise RaconError(f"WindowConfig.split_block_s must be > 0, got {self.split_block_s}")


def window_embedding(
    root_pos: torch.Tensor, root_rot: torch.Tensor, key_body_pos: torch.Tensor, fps: float = CONTROL_HZ
) -> tuple[torch.Tensor, torch.Tensor]:
    """Embeddings of B windows of W frames.

    root_pos (B, W, 3) [m] world; root_rot (B, W, 4) xyzw; key_body_pos (B, W, 5, 3) [m] world;
    fps [Hz]. Returns (embedding (B, 45) float32 in the order of :data:`WINDOW_FEATURE_NAMES`,
    mean horizontal root speed of each window (B,) [m/s]).
    """
    if root_pos.dim() != 3 or root_pos.shape[-1] != 3 or root_pos.shape[1] < 2:
        raise RaconError(f"root_pos must have shape (B, W >= 2, 3), got {tuple(root_pos.shape)}")
    b, w = root_pos.shape[:2]
    if tuple(root_rot.shape) != (b, w, 4) or tuple(key_body_pos.shape) != (b, w, len(KEY_BODIES), 3):
        raise RaconError(
            f"root_rot must be {(b, w, 4)} and key_body_pos {(b, w, len(KEY_BODIES), 3)}, got {tuple(root_rot.shape)} and {tuple(key_body_pos.shape)}"
        )
    root_pos, key_body_pos = root_pos.float(), key_body_pos.float()
    heading = yaw(root_rot.float())  # (B, W) [rad]

    def to_heading(v: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
        """Vectors (..., 3) in the heading frame: their x, y rotated by minus the heading."""
        return torch.cat([rotate_xy(v[..., :2], -angle), v[..., 2:]], dim=-1)

    vel = to_heading(torch.diff(root_pos, dim=1) * fps, heading[:, :-1])  # (B, W-1, 3)
    yaw_rate = (torch.remainder(torch.diff(heading, dim=1) + math.pi, 2 * math.pi) - math.pi) * fps
    rel = to_heading(key_body_pos - root_pos[:, :, None], heading[..., None])  # (B, W, 5, 3)
    rel_speed = torch.linalg.vector_norm(torch.diff(rel, dim=1), dim=-1) * fps  # (B, W-1, 5)
    dynamic = torch.cat([vel, yaw_rate[..., None]], dim=-1)
    pose = torch.cat([root_pos[..., 2:3], rel.reshape(b, w, -1)], dim=-1)
    embedding = torch.cat(
        [dynamic.mean(1), pose.mean(1), dynamic.std(1, correction=0), pose.std(1, correction=0), rel_speed.mean(1)],
        dim=-1,
    )
    speed = torch.linalg.vector_norm(vel[..., :2], dim=-1).mean(1)
    return embedding, speed


@dataclass(kw_only=True)
class Windows:
    """Embedded windows of one source (a rollout or a database)."""

    embedding: torch.Tensor
    """Window embeddings, float32 (B, 45)."""
    speed: torch.Tensor
    """Mean horizontal root speed of each window [m/s], float32 (B,)."""
    group: torch.Tensor
    """Rollout: the character each window comes from; database: its Real Motion half (0 = A,
    1 = B, -1 = neither). long (B,)."""

    @property
    def count(self) -> int:
        return self.embedding.shape[0]

    def where(self, mask: torch.Tensor) -> Windows:
        return Windows(embedding=self.embedding[mask], speed=self.speed[mask], group=self.group[mask])


def trajectory_windows(traj: Trajectory, config: WindowConfig = WindowConfig()) -> Windows:
    """Windows of ``config.window_frames`` frames every ``config.stride_frames`` frames that lie
    entirely inside each character's first episode; ``group`` is the character index."""
    w, t = config.window_frames, traj.num_steps
    device = traj.root_pos.device
    if t < w:
        return _empty(device)
    starts = torch.arange(0, t - w + 1, config.stride_frames, device=device)
    length = first_episode_length(traj.dones)
    valid = starts[:, None] + w <= length[None, :]  # (K, N)
    k, env = valid.nonzero(as_tuple=True)
    embeddings, speeds = [], []
    for lo in range(0, len(k), WINDOW_CHUNK):  # bounded memory for thousands of characters
        frames = starts[k[lo : lo + WINDOW_CHUNK]][:, None] + torch.arange(w, device=device)  # (B, W)
        cols = env[lo : lo + WINDOW_CHUNK, None]
        e, v = window_embedding(
            traj.root_pos[frames, cols], traj.root_rot[frames, cols], traj.key_body_pos[frames, cols], traj.fps
        )
        embeddings.append(e), speeds.append(v)
    if not embeddings:
        return _empty(device)
    return Windows(embedding=torch.cat(embeddings), speed=torch.cat(speeds), group=env)


def motion_windows(
    root_pos: np.ndarray,
    root_rot: np.ndarray,
    key_body_pos: np.ndarray,
    segments: np.ndarray,
    config: WindowConfig = WindowConfig(),
    fps: float = CONTROL_HZ,
    device: str | torch.device = "cpu",
) -> Windows:
    """Windows of motion-capture frames (every ``config.real_stride_frames``), never crossing a
    motion boundary, with their Real Motion half in ``group``.

    root_pos (F, 3) [m]; root_rot (F, 4) xyzw; key_body_pos (F, 5, 3) [m]; segments (S, 2) int:
    [first, end) frame of each motion.
    """
    w = config.window_frames
    block_frames = max(1, int(round(config.split_block_s * fps)))
    starts, halves = [], []
    for first, end in np.asarray(segments, dtype=np.int64):
        n = end - first
        if n < w:
            continue
        offsets = np.arange(0, n - w + 1, config.real_stride_frames)
        block = min(block_frames, n // 2)
        a, b = offsets // block, (offsets + w - 1) // block
        starts.append(first + offsets)
        halves.append(np.where((a == b) & (block >= w), a % 2, -1))
    if not starts:
        return _empty(device)
    start = np.concatenate(starts)
    frames = start[:, None] + np.arange(w)
    t = lambda x: torch.as_tensor(np.ascontiguousarray(x[frames]), dtype=torch.float32, device=device)  # noqa: E731
    embedding, speed = window_embedding(t(root_pos), t(root_rot), t(key_body_pos), fps)
    return Windows(
        embedding=embedding, speed=speed, group=torch.as_tensor(np.concatenate(halves), dtype=torch.long, device=device)
    )


def motion_segments(frame_motion: np.ndarray) -> np.ndarray:
    """[first, end) frames (S, 2) of each run of equal motion index in ``frame_motion`` (F,)."""
    frame_motion = np.asarray(frame_motion)
    if len(frame_motion) == 0:
        return np.zeros((0, 2), dtype=np.int64)
    cuts = np.flatnonzero(np.diff(frame_motion) != 0) + 1
    first = np.concatenate([[0], cuts])
    end = np.concatenate([cuts, [len(frame_motion)]])
    return np.stack([first, end], axis=1)


def database_windows(
    db: MotionDatabase, config: WindowConfig = WindowConfig(), device: str | torch.device = "cpu"
) -> Windows:
    """Every window of a motion database (its Real Motion reference)."""
    key_ids = load_skeleton().key_body_ids
    return motion_windows(
        db.root_pos, db.root_rot, db.body_pos[:, key_ids], motion_segments(db.frame_motion), config, db.fps, device
    )


def _empty(device) -> Windows:
    return Windows(
        embedding=torch.zeros(0, WINDOW_DIM, device=device), speed=torch.zeros(0, device=device),
        group=torch.zeros(0, dtype=torch.long, device=device),
    )  # fmt: skip
