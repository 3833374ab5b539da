"""Headless video of a recorded :class:`~racon_warp.rollout.trajectory.Trajectory`: Newton's
ray-traced sensor camera (``newton.sensors.SensorCamera``, runs on CPU), a translucent ghost of the retrieved
reference, and an overlay with the command stick and the active database. GIF through Pillow;
MP4 through an ``ffmpeg`` executable (``imageio-ffmpeg``'s bundled one, or ``ffmpeg`` on PATH).

The render model is separate from the simulation: world 0 holds the character, world 1 the
ghost, the ground is shared; each frame the recorded body transforms are written into its state.
Both worlds are rendered from the same camera in one call and composited: where the ghost is in
front of everything in the character's view, its colour is blended in with opacity
:data:`~racon_warp.export.style.GHOST_OPACITY`.
"""

from __future__ import annotations

import math
import shutil
import subprocess
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import RaconError
from ..fileio.files import atomic_write, check_output_file
from ..fileio.marks import MARK, written_by_racon
from ..rollout.trajectory import EXPORT_FIELDS, Trajectory
from .files import atomic_output
from .scene import DisplayScene
from .style import GHOST_OPACITY, database_color

SUFFIXES = (".gif", ".mp4")
SKY_RGBA = (205, 218, 232, 255)


@dataclass(frozen=True, kw_only=True)
class VideoConfig:
    """How a rollout is filmed."""

    width: int = 320
    """Image width [px] (even, for MP4)."""
    height: int = 240
    """Image height [px] (even, for MP4)."""
    fov_deg: float = 45.0
    """Vertical field of view [deg]."""
    distance: float = 4.0
    """Horizontal distance of the camera from the character [m]."""
    height_m: float = 1.6
    """Camera height above the ground [m]."""
    azimuth_deg: float = -90.0
    """Direction from the character to the camera in the world frame [deg] (-90: camera on -y, looking along +y)."""
    smoothing_s: float = 0.5
    """Time constant of the camera's follow of the character [s]."""
    shadows: bool = True
    """Ray-traced shadows of the character."""
    max_stick_speed: float = 4.0
    """Speed [m/s] drawn as a full deflection of the command stick."""
    env: int = 0
    """Which character of the rollout to film."""

    def __post_init__(self):
        for name in ("width", "height"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 16 or v % 2:
                raise RaconError(f"VideoConfig.{name} must be an even whole number >= 16, got {v!r}")
        if not 1.0 <= self.fov_deg <= 170.0:
            raise RaconError(f"VideoConfig.fov_deg must be in [1, 170], got {self.fov_deg}")
        if self.distance <= 0 or self.smoothing_s < 0 or self.max_stick_speed <= 0:
            raise RaconError(
                f"VideoConfig.distance and max_stick_speed must be > 0 and smoothing_s >= 0, got {self.distance}, {self.max_stick_speed}, {self.smoothing_s}"
            )


def follow_camera(root_pos: np.ndarray, fps: float, config: VideoConfig) -> tuple[np.ndarray, np.ndarray]:
    """Camera eye and target per frame [m], world, each (num_frames, 3): the target follows the
    character's horizontal root position (``root_pos`` (num_frames, 3) [m]) with a first-order
    lag of ``smoothing_s`` at a fixed height of 0.9 m; the eye sits ``distance`` away towards
    ``azimuth_deg`` at ``height_m``."""
    root_pos = np.asarray(root_pos, np.float64)
    target = np.empty_like(root_pos)
    alpha = 1.0 if config.smoothing_s == 0 else 1.0 - math.exp(-1.0 / (fps * config.smoothing_s))
    current = root_pos[0, :2].copy()
    for k, p in enumerate(root_pos):
        current += alpha * (p[:2] - current)
        target[k, :2] = current
    target[:, 2] = 0.9
    a = math.radians(config.azimuth_deg)
    eye = target + np.array([config.distance * math.cos(a), config.distance * math.sin(a), 0.0])
    eye[:, 2] = config.height_m
    return eye, target


def look_at_quat(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Orientation (xyzw) of a camera at ``eye`` looking at ``target`` with z up, in the
    convention of Newton's sensor camera (looks along its local -z, +y up, +x right)."""
    from .. import quat

    forward = np.asarray(target, np.float64) - np.asarray(eye, np.float64)
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    return quat.from_matrix(np.stack([right, up, -forward], axis=1))


def stick_position(
    direction: np.ndarray, speed: float, eye: np.ndarray, target: np.ndarray, max_speed: float
) -> tuple[float, float]:
    """Command stick deflection (x right, y up, each in [-1, 1]) as seen from the camera: the
    world-frame ``direction`` (2,) scaled by ``speed / max_speed`` (clipped to 1), expressed in
    the camera's ground frame (up = the camera's forward projected on the ground)."""
    f = np.asarray(target[:2], np.float64) - np.asarray(eye[:2], np.float64)
    f /= max(np.linalg.norm(f), 1e-9)
    r = np.array([f[1], -f[0]])
    mag = min(max(float(speed), 0.0) / max_speed, 1.0)
    d = np.asarray(direction, np.float64)
    return float(mag * d @ r), float(mag * d @ f)


def _rgb255(color) -> tuple[int, int, int]:
    return tuple(int(round(255 * c)) for c in color)


def _font(size: int):
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow without FreeType sizes
        return ImageFont.load_default()


def draw_overlay(
    image: np.ndarray, *, database: str, speed: float, stick: tuple[float, float], time_s: float, clip: int
) -> np.ndarray:
    """The image (H, W, 3) uint8 with the overlay: the active database (name on a swatch of its
    colour), the commanded speed, time and clip at the top left; the command stick (a circle,
    a dot at the deflection ``stick``) at the bottom right."""
    from PIL import Image, ImageDraw

    h, w = image.shape[:2]
    img = Image.fromarray(image)
    draw = ImageDraw.Draw(img)
    scale = max(h / 240.0, 0.5)
    font = _font(int(12 * scale))
    pad = int(6 * scale)
    sw = int(12 * scale)
    draw.rectangle([pad, pad, pad + sw, pad + sw], fill=_rgb255(database_color(database)), outline=(20, 20, 20))
    draw.text((2 * pad + sw, pad - 1), f"db: {database}", fill=(15, 15, 15), font=font)
    draw.text(
        (pad, 2 * pad + sw), f"cmd {speed:.2f} m/s   t {time_s:5.2f} s   clip {clip}", fill=(15, 15, 15), font=font
    )
    radius = int(26 * scale)
    cx, cy = w - pad - radius, h - pad - radius
    draw.ellipse(
        [cx - radius, cy - radius, cx + radius, cy + radius],
        outline=(30, 30, 30),
        width=max(1, int(2 * scale)),
        fill=(235, 235, 235),
    )
    sx, sy = cx + stick[0] * radius, cy - stick[1] * radius
    draw.line([cx, cy, sx, sy], fill=(30, 30, 30), width=max(1, int(2 * scale)))
    dot = max(2, int(5 * scale))
    draw.ellipse([sx - dot, sy - dot, sx + dot, sy + dot], fill=(200, 40, 40))
    return np.asarray(img)


class TrajectoryRenderer:
    """Ray-traced frames of one character and its ghost (see the module docstring)."""

    def __init__(self, config: VideoConfig = VideoConfig(), device: str = "cpu", asset=None):
        import warp as wp
        from newton.sensors import SensorCamera

        self.config = config
        self.scene = DisplayScene(device, asset)
        self.device = self.scene.device
        self.camera = SensorCamera(self.scene.model)
        self.camera.create_default_light(enable_shadows=config.shadows)
        self.camera.default_render_config.enable_shadows = config.shadows
        self.camera.default_render_config.enable_textures = True
        self.camera.assign_checkerboard_material(shape_indices=[self.scene.ground_shape])
        r, g, b, a = SKY_RGBA
        self.camera.default_clear_data = SensorCamera.ClearData(clear_color=r | g << 8 | b << 16 | a << 24)
        w, h = config.width, config.height
        self._rays = SensorCamera.compute_camera_rays_pinhole(
            w, h, camera_fov=math.radians(config.fov_deg), device=self.device
        )
        self._color = self.camera.allocate_image_color(2, w, h)
        self._depth = self.camera.allocate_image_depth(2, w, h)
        self._shape = self.camera.allocate_image_shape_index(2, w, h)
        self._views = wp.array([0, 1], dtype=wp.int32, device=self.device)
        self._camera_tf = wp.zeros(2, dtype=wp.transformf, device=self.device)

    def render(self, body_pos, body_rot, ref_body_pos, ref_body_rot, database: str, eye, target) -> np.ndarray:
        """One frame, (height, width, 3) uint8. body_pos / ref_body_pos (num_bodies, 3) [m] and
        body_rot / ref_body_rot (num_bodies, 4) xyzw, world; eye, target (3,) [m] of the camera."""
        scene = self.scene
        scene.set_pose(body_pos, body_rot, ref_body_pos, ref_body_rot)
        scene.set_database(database)
        scene.model.bvh_refit_shapes(scene.state)
        pose = np.concatenate([np.asarray(eye, np.float32), look_at_quat(eye, target).astype(np.float32)])
        self._camera_tf.assign(np.stack([pose, pose]))
        self.camera.update(
            scene.state, self._camera_tf, self._rays,
            color_image=self._color, depth_image=self._depth, shape_index_image=self._shape, world_indices=self._views,
        )  # fmt: skip
        h, w = self.config.height, self.config.width
        rgb = self._color.numpy().view(np.uint8).reshape(2, h, w, 4)[..., :3].astype(np.float32)
        depth = self._depth.numpy()
        ghost = scene.is_ghost_shape(self._shape.numpy()[1])
        in_front = ghost & ((depth[0] <= 0.0) | (depth[1] < depth[0]))
        out = np.where(in_front[..., None], (1.0 - GHOST_OPACITY) * rgb[0] + GHOST_OPACITY * rgb[1], rgb[0])
        return np.clip(out + 0.5, 0, 255).astype(np.uint8)


def render_trajectory(
    trajectory: Trajectory,
    config: VideoConfig = VideoConfig(),
    progress=None,
    renderer: TrajectoryRenderer | None = None,
) -> list[np.ndarray]:
    """Every frame of character ``config.env`` with overlay, each (height, width, 3) uint8."""
    e = config.env
    if not 0 <= e < trajectory.num_envs:
        raise RaconError(f"VideoConfig.env {e} outside the trajectory's {trajectory.num_envs} characters")
    traj = (
        trajectory.require(*EXPORT_FIELDS, "database_names").select([e]).numpy()
    )  # only the filmed character to the host
    renderer = renderer or TrajectoryRenderer(config)
    eye, target = follow_camera(traj.body_pos[:, 0, 0], traj.fps, config)
    frames = []
    for k in range(traj.num_steps):
        name = traj.database_name(k)
        image = renderer.render(
            traj.body_pos[k, 0],
            traj.body_rot[k, 0],
            traj.ref_body_pos[k, 0],
            traj.ref_body_rot[k, 0],
            name,
            eye[k],
            target[k],
        )
        speed = float(traj.command_speed[k, 0])
        stick = stick_position(traj.command_direction[k, 0], speed, eye[k], target[k], config.max_stick_speed)
        frames.append(
            draw_overlay(image, database=name, speed=speed, stick=stick, time_s=k / traj.fps, clip=int(traj.clip[k, 0]))
        )
        if progress is not None:
            progress(k)
    return frames


def ffmpeg_executable() -> str | None:
    """``imageio-ffmpeg``'s bundled ffmpeg if installed, else ``ffmpeg`` on PATH, else None."""
    try:
        import imageio_ffmpeg

        return imageio_ffmpeg.get_ffmpeg_exe()
    except Exception:
        return shutil.which("ffmpeg")


def check_video_path(path: str | Path, overwrite: bool = True) -> Path:
    """Validate a video output path before any work (suffix, folder, an encoder for .mp4; an
    existing file only with ``overwrite`` or when racon wrote it)."""
    path = check_output_file(path, "video", suffixes=SUFFIXES, overwrite=overwrite, ours=written_by_racon)
    if path.suffix.lower() == ".mp4" and ffmpeg_executable() is None:
        raise RaconError(
            f"writing {path} needs ffmpeg: pip install imageio-ffmpeg, or put ffmpeg on PATH; .gif works without it"
        )
    return path


def gif_durations_ms(num_frames: int, fps: float) -> list[int]:
    """Per-frame GIF durations [ms], multiples of 10 ms (GIF's unit) whose running sum stays
    within 5 ms of ``k / fps``: 30 fps becomes 30, 30, 40, ... ms instead of drifting."""
    edges = [int(round(k * 100.0 / fps)) * 10 for k in range(num_frames + 1)]
    return [max(b - a, 10) for a, b in zip(edges[:-1], edges[1:])]


def write_video(frames: list[np.ndarray], path: str | Path, fps: float) -> Path:
    """Write frames ((H, W, 3) uint8 each) as a GIF or MP4, atomically."""
    path = check_video_path(path)
    if not frames:
        raise RaconError(f"no frames to write to {path}")
    if path.suffix.lower() == ".gif":
        from PIL import Image

        images = [
            Image.fromarray(f).quantize(colors=255, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE)
            for f in frames
        ]
        durations = gif_durations_ms(len(frames), fps)
        return atomic_write(
            path,
            lambda f: images[0].save(
                f,
                format="GIF",
                save_all=True,
                append_images=images[1:],
                duration=durations,
                loop=0,
                disposal=1,
                comment=MARK,
            ),
        )
    h, w = frames[0].shape[:2]
    with atomic_output(path) as tmp:  # ffmpeg writes to a path
        cmd = [
            ffmpeg_executable(), "-loglevel", "error", "-y", "-f", "rawvideo", "-pix_fmt", "rgb24", "-s", f"{w}x{h}",
            "-r", f"{fps}", "-i", "-", "-an", "-c:v", "libx264", "-pix_fmt", "yuv420p", "-metadata", f"comment={MARK}", "-f", "mp4", str(tmp),
        ]  # fmt: skip
        proc = subprocess.run(
            cmd, input=b"".join(np.ascontiguousarray(f).tobytes() for f in frames), capture_output=True
        )
        if proc.returncode != 0:
            raise RaconError(f"ffmpeg could not write {path}: {proc.stderr.decode(errors='replace').strip()[-300:]}")
    return path
