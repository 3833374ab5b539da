"""BVH motions of the CMU 31-joint skeleton, retargeted onto ours.

The CMU conversion is y up with the rest pose facing +z, in units of 1/0.056444 m (pass another
``scale`` for other BVH sources). Rotations transfer joint by joint with rest-pose alignment
(:mod:`racon_warp.motion.retarget`); the root follows the Hips joint. Our feet, hands and spine
take the twist of their source joints; fingers, toes and clavicles have no counterpart.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from ... import quat
from ...character import load_skeleton
from ...limits import check_memory
from ..motion import Motion, MotionError, check_frame_count, check_motion
from ..retarget import Z_UP_FROM_Y_UP_FACING_Z, transfer

CMU_SCALE = 0.056444
"""Metres per CMU BVH unit."""

# our body -> (CMU joint, CMU joint whose offset is the bone direction, or None)
CMU_MAP = {
    "pelvis": ("Hips", None),
    "torso": ("Spine1", "Neck1"),
    "head": ("Head", None),
    "right_upper_arm": ("RightArm", "RightForeArm"),
    "right_lower_arm": ("RightForeArm", "RightHand"),
    "right_hand": ("RightHand", None),
    "left_upper_arm": ("LeftArm", "LeftForeArm"),
    "left_lower_arm": ("LeftForeArm", "LeftHand"),
    "left_hand": ("LeftHand", None),
    "right_thigh": ("RightUpLeg", "RightLeg"),
    "right_shin": ("RightLeg", "RightFoot"),
    "right_foot": ("RightFoot", "RightToeBase"),
    "left_thigh": ("LeftUpLeg", "LeftLeg"),
    "left_shin": ("LeftLeg", "LeftFoot"),
    "left_foot": ("LeftFoot", "LeftToeBase"),
}
# Bodies whose bone continues the parent's (hands, head) reuse the parent's direction.
_INHERIT = {"right_hand": "right_lower_arm", "left_hand": "left_lower_arm", "head": "torso"}


class BvhSkeleton:
    """Parsed hierarchy: joint names, parents, offsets and channel layout."""

    def __init__(self):
        self.names: list[str] = []
        self.parents: list[int] = []
        self.offsets: list[np.ndarray] = []
        self.channels: list[list[str]] = []

    def index(self, name: str) -> int:
        return self.names.index(name)


CHANNEL_NAMES = ("Xposition", "Yposition", "Zposition", "Xrotation", "Yrotation", "Zrotation")
MAX_JOINTS = 1024
"""More joints than any motion-capture skeleton: a larger HIERARCHY is a corrupt file."""


def _number(token: str, kind: type, path: Path, what: str):
    try:
        value = kind(token)
    except ValueError:
        raise MotionError(f"{path}: {what} must be a number, got {token[:40]!r}") from None
    if kind is float and not np.isfinite(value):
        raise MotionError(f"{path}: {what} must be finite, got {token[:40]!r}")
    return value


MAX_HIERARCHY_CHARS = 1 << 20
"""Longest HIERARCHY section [bytes] (1 MiB; a 31-joint CMU hierarchy is about 5 kB): the
section is split into words, the frames after it never are."""
_HEADER_SLACK = 1 << 12
"""Bytes read past :data:`MAX_HIERARCHY_CHARS` for the ``Frames:``/``Frame Time:`` lines [bytes]."""
# ASCII whitespace only: the head is decoded as latin-1, where \s would also match bytes 0x85 and
# 0xA0, which occur inside UTF-8 characters (a joint named "àMOTION")
_MOTION = re.compile(r"(?<!\S)MOTION(?!\S)", re.ASCII)
_MOTION_HEADER = re.compile(r"\s+Frames:\s+(\S+)\s+Frame\s+Time:\s+(\S+)", re.ASCII)
_SCAN_CHUNK = 1 << 20
"""Bytes read at a time when looking past a parse error [bytes]."""


def _parse(path: Path) -> tuple[BvhSkeleton, np.ndarray, float]:
    """The hierarchy (split into words) from the file's head, then the frames parsed by numpy
    straight from the file: memory is one float64 per value and the head, never the file's text
    (a 224 MB file took 6.8 GB as words, then 1.25 GiB as one text and its slice)."""
    with open(path, "rb") as f:
        size = os.fstat(f.fileno()).st_size  # of the file opened, not of whatever the name meant before
        # latin-1: a character per byte, so positions in the head are the file's offsets
        head = f.read(MAX_HIERARCHY_CHARS + _HEADER_SLACK).decode("latin-1")
        return _parse_open(path, f, head, size)


def _parse_open(path: Path, f, text: str, size: int) -> tuple[BvhSkeleton, np.ndarray, float]:
    """:func:`_parse` of the open file ``f`` (``size`` bytes) whose head is ``text``."""
    motion = _MOTION.search(text, 0, MAX_HIERARCHY_CHARS + 1)
    if motion is None and size > MAX_HIERARCHY_CHARS:
        raise MotionError(
            f"{path}: no MOTION section in the first {MAX_HIERARCHY_CHARS} bytes (MAX_HIERARCHY_CHARS; not a BVH file?)"
        )
    hierarchy = text[: motion.start()] if motion else text
    tokens = hierarchy.encode("latin-1").decode(errors="replace").split() + (["MOTION"] if motion else [])
    skel = BvhSkeleton()
    stack: list[int] = []
    i = 0
    pending_site = False

    def need(n: int) -> list[str]:
        if i + n > len(tokens):
            raise MotionError(f"{path}: unexpected end of file in the HIERARCHY section (truncated?)")
        return tokens[i : i + n]

    if need(1)[0] != "HIERARCHY":
        raise MotionError(f"{path}: not a BVH file (no HIERARCHY header)")
    i = 1
    while i < len(tokens) and tokens[i] != "MOTION":
        tok = tokens[i]
        if tok in ("ROOT", "JOINT"):
            name = need(2)[1]
            if len(skel.names) >= MAX_JOINTS:
                raise MotionError(f"{path}: more than {MAX_JOINTS} joints in HIERARCHY")
            if (tok == "ROOT") != (not stack) or (stack and stack[-1] < 0):
                raise MotionError(f"{path}: {tok} {name[:40]!r} in the wrong place in HIERARCHY")
            skel.names.append(name)
            skel.parents.append(stack[-1] if stack else -1)
            skel.offsets.append(np.zeros(3))
            skel.channels.append([])
            i += 2
        elif tok == "End":
            pending_site = True
            i += 2
        elif tok == "{":
            stack.append(-2 if pending_site else len(skel.names) - 1)
            pending_site = False
            i += 1
        elif tok == "}":
            if not stack:
                raise MotionError(f"{path}: unbalanced braces in HIERARCHY")
            stack.pop()
            i += 1
        elif tok == "OFFSET":
            vals = need(4)[1:]
            offset = np.array([_number(v, float, path, "OFFSET") for v in vals])
            if stack and stack[-1] >= 0:
                skel.offsets[stack[-1]] = offset
            i += 4
        elif tok == "CHANNELS":
            n = _number(need(2)[1], int, path, "CHANNELS count")
            if not stack or stack[-1] < 0 or not 0 <= n <= len(CHANNEL_NAMES):
                raise MotionError(f"{path}: CHANNELS {n} outside a joint or not in [0, {len(CHANNEL_NAMES)}]")
            names = need(2 + n)[2:]
            unknown = [c for c in names if c not in CHANNEL_NAMES]
            if unknown:
                raise MotionError(f"{path}: unknown channel {unknown[0][:40]!r} (expected {', '.join(CHANNEL_NAMES)})")
            skel.channels[stack[-1]] = names
            i += 2 + n
        else:
            raise MotionError(f"{path}: unexpected token {tok!r} in HIERARCHY")
        # A JOINT inside braces of its parent: fix parents of joints pushed after an End Site.
        if skel.parents and skel.parents[-1] == -2:
            raise MotionError(f"{path}: a JOINT inside an End Site")
    if i >= len(tokens):
        raise MotionError(f"{path}: no MOTION section (truncated?)")
    if stack:
        raise MotionError(f"{path}: unbalanced braces in HIERARCHY")
    if not skel.names:
        raise MotionError(f"{path}: no joints in HIERARCHY")
    header = _MOTION_HEADER.match(text, motion.end())
    try:
        if header is None or (header.end() == len(text) < size):  # the head may end inside the header's last value
            raise ValueError
        num_frames = int(header[1])
        frame_time = float(header[2])
    except ValueError:
        raise MotionError(f"{path}: malformed MOTION header (Frames:/Frame Time:)") from None
    if num_frames < 1:
        raise MotionError(f"{path}: Frames must be >= 1, got {num_frames}")
    check_frame_count(num_frames, str(path))
    width = sum(len(c) for c in skel.channels)
    # the values announced and one more (so that text stuck to the last one is read, and refused),
    # but no more than the rest of the file can hold (one per 2 bytes)
    count = max(0, min(num_frames * width + 1, (size - header.end()) // 2 + 1))
    check_memory(8 * count, str(path), "its MOTION values as float64", MotionError)
    f.seek(header.end())
    try:
        values = np.fromfile(f, dtype=np.float64, count=count, sep=" ")
    except ValueError:
        f.seek(header.end())
        if any(chunk.strip() for chunk in iter(lambda: f.read(_SCAN_CHUNK), b"")):
            raise MotionError(f"{path}: non-numeric channel values in MOTION") from None
        values = np.zeros(0)  # nothing but whitespace after the header (numpy refuses that too)
    if len(values) < num_frames * width:
        frame = len(values) // max(width, 1)
        raise MotionError(f"{path}: frame {frame}: file ends early ({num_frames} frames of {width} channels announced)")
    data = values[: num_frames * width].reshape(num_frames, width)
    bad = ~np.isfinite(data).all(axis=1)
    if bad.any():
        raise MotionError(f"{path}: frame {int(np.argmax(bad))}: channel values are not finite")
    return skel, data, frame_time


def _global_rotations(skel: BvhSkeleton, data: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Global joint rotations (T, J, 4) xyzw and root position (T, 3), BVH units and frame."""
    t = len(data)
    glob = np.zeros((t, len(skel.names), 4))
    root_pos = np.zeros((t, 3))
    col = 0
    axes = {"X": np.array([1.0, 0, 0]), "Y": np.array([0, 1.0, 0]), "Z": np.array([0, 0, 1.0])}
    for j, chans in enumerate(skel.channels):
        local = np.zeros((t, 4))
        local[:, 3] = 1.0
        for ch in chans:
            v = data[:, col]
            col += 1
            if ch.endswith("position"):
                if skel.parents[j] == -1:
                    root_pos[:, "XYZ".index(ch[0])] = v
            else:
                local = quat.mul(local, quat.from_axis_angle(np.broadcast_to(axes[ch[0]], (t, 3)), np.radians(v)))
        p = skel.parents[j]
        glob[:, j] = local if p < 0 else quat.mul(glob[:, p], local)
    return glob, root_pos


def load_bvh(path: str | Path, *, label: str = "", scale: float = CMU_SCALE) -> Motion:
    path = Path(path)
    bvh, data, frame_time = _parse(path)
    missing = sorted({j for j, c in CMU_MAP.values() for j in (j, c) if j} - set(bvh.names))
    if missing:
        raise MotionError(f"{path}: wrong skeleton: CMU joints {missing} are missing (found {len(bvh.names)} joints)")
    if not frame_time > 0:
        raise MotionError(f"{path}: Frame Time must be > 0, got {frame_time}")
    glob, root_pos = _global_rotations(bvh, data)
    dirs = {}
    for body, (_, child) in CMU_MAP.items():
        if child is not None:
            dirs[body] = bvh.offsets[bvh.index(child)]
    for body, parent in _INHERIT.items():
        dirs[body] = dirs[parent]
    skel = load_skeleton()
    c = Z_UP_FROM_Y_UP_FACING_Z
    root_rot, dofs = transfer(skel, glob, dirs, {b: bvh.index(j) for b, (j, _) in CMU_MAP.items()}, c, c)
    motion = Motion(
        fps=1.0 / frame_time,
        root_pos=quat.rotate(np.broadcast_to(c, (len(data), 4)), root_pos * scale),
        root_rot=root_rot,
        dofs=dofs,
        label=label or path.stem,
        source=str(path),
    )
    check_motion(motion, limit_margin=np.pi)
    return motion
