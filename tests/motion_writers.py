"""Writers of motion files in third-party layouts, from real motion of the repository's set: the
loader tests read them back and must recover the motion. Each inverts the transfer its loader
documents (no third-party files of these formats are in the repository)."""

from __future__ import annotations

import numpy as np

from racon_warp import quat
from racon_warp.motion.formats import amass
from racon_warp.motion.formats import bvh as bvh_format
from racon_warp.motion.retarget import Z_UP_FROM_Y_UP_FACING_Z, align, rest_bone_directions


def write_amp_npy(motion, path, *, is_local: bool = True) -> None:
    """An IsaacGymEnvs/poselib ``.npy`` (our skeleton, z up) with local or global rotations."""
    skel = motion.skeleton
    glob = motion.body_rot
    rot = glob.copy()
    if is_local:
        for b in range(1, skel.num_bodies):
            rot[:, b] = quat.mul(quat.conj(glob[:, skel.parents[b]]), glob[:, b])
    tree = {
        "node_names": list(skel.body_names),
        "parent_indices": {"arr": skel.parents.copy()},
        "local_translation": {"arr": skel.offsets.copy()},
    }
    data = {
        "rotation": {"arr": rot},
        "root_translation": {"arr": motion.root_pos.copy()},
        "skeleton_tree": tree,
        "fps": motion.fps,
        "is_local": is_local,
    }
    np.save(path, data, allow_pickle=True)


# CMU joint -> (parent joint, our body it carries or None)
_BVH_JOINTS = {
    "Hips": (None, "pelvis"),
    "LeftUpLeg": ("Hips", "left_thigh"), "LeftLeg": ("LeftUpLeg", "left_shin"), "LeftFoot": ("LeftLeg", "left_foot"), "LeftToeBase": ("LeftFoot", None),
    "RightUpLeg": ("Hips", "right_thigh"), "RightLeg": ("RightUpLeg", "right_shin"), "RightFoot": ("RightLeg", "right_foot"), "RightToeBase": ("RightFoot", None),
    "Spine1": ("Hips", "torso"), "Neck1": ("Spine1", None), "Head": ("Neck1", "head"),
    "LeftArm": ("Spine1", "left_upper_arm"), "LeftForeArm": ("LeftArm", "left_lower_arm"), "LeftHand": ("LeftForeArm", "left_hand"),
    "RightArm": ("Spine1", "right_upper_arm"), "RightForeArm": ("RightArm", "right_lower_arm"), "RightHand": ("RightForeArm", "right_hand"),
}  # fmt: skip


def write_cmu_bvh(motion, path, *, scale: float = bvh_format.CMU_SCALE) -> None:
    """A BVH with the CMU joint names the loader maps (y up, rest pose facing +z, CMU units).

    Bone offsets are ours in the CMU frame; rotations invert the loader's transfer
    ``ours_b = C G_j C^-1 A_b`` (A_b aligns our rest bone with the source's). Channels are
    Zrotation Yrotation Xrotation, except the root's Yrotation Xrotation Zrotation (yaw first,
    away from the Euler singularity).
    """
    skel = motion.skeleton
    t = motion.num_frames
    c = Z_UP_FROM_Y_UP_FACING_Z
    c_inv = quat.conj(c)
    ours_dirs = rest_bone_directions(skel)
    names = list(_BVH_JOINTS)
    offsets = {}
    for j, (parent, body) in _BVH_JOINTS.items():
        if j == "Neck1":
            vec = skel.offsets[skel.body_index("head")]
        elif body is None:  # toes: 10 cm along the foot
            vec = 0.1 * ours_dirs[skel.body_index(_BVH_JOINTS[parent][1])]
        elif j == "Head":
            vec = np.zeros(3)
        else:
            vec = skel.offsets[skel.body_index(body)] if parent else np.zeros(3)
        offsets[j] = quat.rotate(c_inv, vec) / scale
    # the loader's rest direction of each body is the offset of its CMU child joint
    child_of = {b: ch for b, (_, ch) in bvh_format.CMU_MAP.items() if ch}
    glob = {}
    for j, (parent, body) in _BVH_JOINTS.items():
        if body is None:
            glob[j] = glob[parent]
            continue
        b = skel.body_index(body)
        src = body if body in child_of else bvh_format._INHERIT.get(body)
        a = np.array([0.0, 0, 0, 1])
        if src is not None and body != "pelvis":
            a = align(ours_dirs[b], quat.rotate(c, offsets[child_of[src]]))
        g = motion.body_rot[:, b]
        glob[j] = quat.mul(
            quat.mul(quat.mul(np.broadcast_to(c_inv, g.shape), g), np.broadcast_to(quat.conj(a), g.shape)),
            np.broadcast_to(c, g.shape),
        )
    columns = [quat.rotate(np.broadcast_to(c_inv, (t, 4)), motion.root_pos) / scale]
    orders = {}
    for j, (parent, _) in _BVH_JOINTS.items():
        local = glob[j] if parent is None else quat.mul(quat.conj(glob[parent]), glob[j])
        order = "yxz" if parent is None else "zyx"
        orders[j] = order
        columns.append(np.degrees(quat.euler_decompose(local, order)))
    lines = ["HIERARCHY"]

    def emit(j: str, depth: int) -> None:
        pad = "  " * depth
        head = "ROOT" if _BVH_JOINTS[j][0] is None else "JOINT"
        chans = " ".join(f"{a.upper()}rotation" for a in orders[j])
        if head == "ROOT":
            chans = "Xposition Yposition Zposition " + chans
        lines.extend(
            [
                f"{pad}{head} {j}",
                f"{pad}{{",
                f"{pad}  OFFSET {' '.join(f'{v:.6f}' for v in offsets[j])}",
                f"{pad}  CHANNELS {len(chans.split())} {chans}",
            ]
        )
        children = [k for k, (p, _) in _BVH_JOINTS.items() if p == j]
        for k in children:
            emit(k, depth + 1)
        if not children:
            lines.extend([f"{pad}  End Site", f"{pad}  {{", f"{pad}    OFFSET 0.0 0.0 0.0", f"{pad}  }}"])
        lines.append(f"{pad}}}")

    emit(names[0], 0)
    lines.extend(["MOTION", f"Frames: {t}", f"Frame Time: {1.0 / motion.fps:.8f}"])
    data = np.concatenate(columns, axis=1)
    lines.extend(" ".join(f"{v:.6f}" for v in row) for row in data)
    path.write_text("\n".join(lines) + "\n")


def write_amass_like(motion, path, fps) -> None:
    """Invert the SMPL transfer: SMPL globals G_j = ours_b * A_b^-1 * C for mapped joints."""
    skel = motion.skeleton
    t = motion.num_frames
    c = Z_UP_FROM_Y_UP_FACING_Z
    ours = rest_bone_directions(skel)
    glob = np.zeros((t, len(amass.SMPL_BODY_JOINTS), 4))
    glob[..., 3] = 1.0
    body_glob = motion.body_rot
    for b, name in enumerate(skel.body_names):
        a = np.array([0.0, 0, 0, 1])
        if name in amass.SMPL_REST_DIRS:
            a = align(ours[b], quat.rotate(c, np.array(amass.SMPL_REST_DIRS[name])))
        g = quat.mul(quat.mul(body_glob[:, b], np.broadcast_to(quat.conj(a), (t, 4))), np.broadcast_to(c, (t, 4)))
        glob[:, amass.SMPL_MAP[name]] = g
    # unmapped joints (spine1/2, neck, collars) carry their parent's rotation (identity local)
    for j, p in enumerate(amass.SMPL_PARENTS):
        if j not in amass.SMPL_MAP.values() and p >= 0:
            glob[:, j] = glob[:, p]
    local = np.zeros_like(glob)
    for j, p in enumerate(amass.SMPL_PARENTS):
        local[:, j] = glob[:, j] if p < 0 else quat.mul(quat.conj(glob[:, p]), glob[:, j])
    poses = np.zeros((t, 156))
    poses[:, :66] = quat.to_rotvec(local).reshape(t, -1)
    trans = motion.root_pos - quat.rotate(glob[:, 0], np.broadcast_to(amass.SMPL_PELVIS_OFFSET, (t, 3)))
    np.savez(path, poses=poses, trans=trans, mocap_framerate=np.array(fps), betas=np.zeros(16), gender="neutral")
