import numpy as np
import pytest

from racon_warp import quat
from racon_warp.character import KEY_BODIES, load_skeleton
from racon_warp.character.kinematics import (
    ForwardKinematics,
    dofs_to_local_rotations,
    forward_kinematics_numpy,
    local_rotations_to_dofs,
)
from racon_warp.motion.formats import read_text

from ..conftest import DEVICES, motion_file

FK_TOL = 1e-5  # [m]


def test_skeleton_matches_deepmimic_figures():
    import json

    skel = load_skeleton()
    assert skel.num_bodies == 15 and skel.num_dofs == 28
    assert set(KEY_BODIES) <= set(skel.body_names)
    # Bone lengths equal DeepMimic's humanoid3d joint offsets (y up there, z up here).
    dm = json.loads(read_text(motion_file("deepmimic/_characters/humanoid3d.txt")))["Skeleton"]["Joints"]
    dm_len = {j["Name"]: np.linalg.norm([j["AttachX"], j["AttachY"], j["AttachZ"]]) for j in dm}
    pairs = {
        "torso": "chest",
        "head": "neck",
        "right_thigh": "right_hip",
        "right_shin": "right_knee",
        "right_foot": "right_ankle",
        "right_upper_arm": "right_shoulder",
        "right_lower_arm": "right_elbow",
        "right_hand": "right_wrist",
    }
    for ours, theirs in pairs.items():
        assert np.linalg.norm(skel.offsets[skel.body_index(ours)]) == pytest.approx(dm_len[theirs], abs=1e-6)
    assert skel.body_mass.sum() == pytest.approx(45.0)


def test_unknown_body_names_the_known_ones():
    with pytest.raises(KeyError, match="pelvis"):
        load_skeleton().body_index("tail")


def test_malformed_asset_is_reported(tmp_path):
    bad = tmp_path / "bad.xml"
    bad.write_text("<mujoco><worldbody><body name='a'>")
    with pytest.raises(ValueError, match="bad.xml"):
        load_skeleton(bad)
    with pytest.raises(FileNotFoundError, match="missing.xml"):
        load_skeleton(tmp_path / "missing.xml")


@pytest.mark.parametrize("device", DEVICES)
def test_fk_kernel_matches_numpy(device):
    skel = load_skeleton()
    rng = np.random.default_rng(1)
    n = 64
    dofs = rng.uniform(skel.dof_lower, skel.dof_upper, size=(n, skel.num_dofs))
    root_pos = rng.normal(size=(n, 3))
    root_rot = quat.normalize(rng.normal(size=(n, 4)))
    ref_pos, ref_rot = forward_kinematics_numpy(skel, root_pos, root_rot, dofs)
    pos, rot = ForwardKinematics(skel, device)(root_pos, root_rot, dofs)
    np.testing.assert_allclose(pos, ref_pos, atol=FK_TOL)
    np.testing.assert_allclose(quat.canonical(rot.astype(np.float64)), quat.canonical(ref_rot), atol=1e-5)


def test_fk_matches_newton():
    import newton
    import warp as wp

    from racon_warp.character import ASSET_PATH

    skel = load_skeleton()
    builder = newton.ModelBuilder()
    builder.add_mjcf(str(ASSET_PATH), floating=True)
    model = builder.finalize("cpu")
    state = model.state()
    rng = np.random.default_rng(2)
    for _ in range(3):
        dofs = rng.uniform(skel.dof_lower, skel.dof_upper)
        root_pos, root_rot = rng.normal(size=3), quat.normalize(rng.normal(size=4))
        q = np.concatenate([root_pos, root_rot, dofs]).astype(np.float32)
        newton.eval_fk(model, wp.array(q, dtype=float), model.joint_qd, state)
        body_q = state.body_q.numpy()
        ref_pos, ref_rot = forward_kinematics_numpy(skel, root_pos[None], root_rot[None], dofs[None])
        np.testing.assert_allclose(body_q[:, :3], ref_pos[0], atol=FK_TOL)
        np.testing.assert_allclose(
            quat.canonical(body_q[:, 3:].astype(np.float64)), quat.canonical(ref_rot[0]), atol=1e-5
        )


def test_dof_rotation_round_trip():
    skel = load_skeleton()
    rng = np.random.default_rng(3)
    dofs = rng.uniform(-1.2, 1.2, size=(100, skel.num_dofs))
    np.testing.assert_allclose(local_rotations_to_dofs(skel, dofs_to_local_rotations(skel, dofs)), dofs, atol=1e-9)
