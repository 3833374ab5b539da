"""Readers are bounded by what a file expands to, not by its size on disk (issue 27, item 3):
decompressed text, frames per motion, checkpoint tensors counted by what a copy would take.
Every hostile file is made here; each limit's error names the limit and the file."""

from __future__ import annotations

import gzip
import json

import pytest
import torch

from racon_warp.learning.checkpoint import MAX_CHECKPOINT_TENSOR_BYTES, CheckpointError, load_checkpoint
from racon_warp.motion import MotionError, load_motion
from racon_warp.motion import motion as motion_module
from racon_warp.motion.formats import MAX_TEXT_MOTION_BYTES, read_text

from ..cli.test_user_errors import fake_checkpoint
from ..conftest import motion_file
from ..motion_writers import write_amass_like, write_amp_npy, write_cmu_bvh


def test_gzip_text_is_refused_at_its_decompressed_budget(tmp_path):
    """The issue's 11 MB .txt.gz of 1 GB of valid JSON took 7.2 GB before a MemoryError traceback:
    now decompression stops at MAX_TEXT_MOTION_BYTES, before any parsing."""
    frames = json.loads(read_text(motion_file("deepmimic/humanoid3d_walk.txt")))["Frames"]
    row = (json.dumps(frames[0]) + ", ").encode()
    path = tmp_path / "long.txt.gz"
    with gzip.open(path, "wb", compresslevel=1) as f:
        f.write(b'{"Loop": "wrap", "Frames": [')
        chunk = row * ((1 << 20) // len(row) + 1)
        for _ in range(MAX_TEXT_MOTION_BYTES // len(chunk) + 2):
            f.write(chunk)
        f.write(row[:-2] + b"]}")
    assert path.stat().st_size < MAX_TEXT_MOTION_BYTES // 20
    with pytest.raises(
        MotionError,
        match=rf"long.txt.gz: decompresses to more than the {MAX_TEXT_MOTION_BYTES} bytes accepted for a text motion file \(MAX_TEXT_MOTION_BYTES\)",
    ):
        load_motion(path)


def test_plain_text_beyond_the_budget_is_refused_before_reading(tmp_path):
    path = tmp_path / "big.bvh"
    with open(path, "wb") as f:
        f.truncate(MAX_TEXT_MOTION_BYTES + 1)  # sparse: nothing is written, and nothing read
    with pytest.raises(
        MotionError,
        match=rf"big.bvh: {MAX_TEXT_MOTION_BYTES + 1} bytes is more than the {MAX_TEXT_MOTION_BYTES} accepted for a text motion file \(MAX_TEXT_MOTION_BYTES\)",
    ):
        load_motion(path)


@pytest.fixture(scope="module")
def walk():
    return load_motion(motion_file("deepmimic/humanoid3d_walk.txt")).resampled(30).ground_aligned()


def test_every_loader_checks_the_frame_count_it_is_given(walk, tmp_path, monkeypatch):
    """The count a file declares is checked before its frames are converted (the bound itself,
    MAX_MOTION_FRAMES, is lowered here to the walk's size so that small files exceed it)."""
    frames = json.loads(read_text(motion_file("deepmimic/humanoid3d_walk.txt")))["Frames"]
    (tmp_path / "walk.txt").write_text(json.dumps({"Loop": "wrap", "Frames": frames}))
    write_cmu_bvh(walk, tmp_path / "walk.bvh")
    write_amp_npy(walk, tmp_path / "walk.npy")
    write_amass_like(walk, tmp_path / "walk.npz", walk.fps)
    limit = walk.num_frames - 1
    monkeypatch.setattr(motion_module, "MAX_MOTION_FRAMES", limit)
    for name in ("walk.txt", "walk.bvh", "walk.npy", "walk.npz"):
        with pytest.raises(
            MotionError,
            match=rf"{name}: \d+ frames is more than the {limit} accepted for one motion \(MAX_MOTION_FRAMES\)",
        ):
            load_motion(tmp_path / name)
    monkeypatch.setattr(motion_module, "MAX_MOTION_FRAMES", 2 * walk.num_frames)
    with pytest.raises(MotionError, match=rf"at 120 fps: \d+ frames is more than the {2 * walk.num_frames} accepted"):
        walk.resampled(120)  # refused before the frames are interpolated


def test_a_stride_0_checkpoint_tensor_counts_what_a_copy_takes(tmp_path):
    """The issue's 5.6 KB checkpoint whose stride-0 tensor asked for 6-12 GB when checked."""
    elements = MAX_CHECKPOINT_TENSOR_BYTES // 4 + 1
    state = fake_checkpoint(discriminator={"net.0.weight": torch.zeros(1).expand(elements)})
    path = tmp_path / "expanded.pt"
    torch.save(state, path)
    assert path.stat().st_size < 100_000
    with pytest.raises(
        CheckpointError,
        match=rf"expanded.pt: tensors take more than the {MAX_CHECKPOINT_TENSOR_BYTES} bytes accepted \(MAX_CHECKPOINT_TENSOR_BYTES, or twice what they store\) once copied; "
        rf"key 'discriminator.net.0.weight' alone is {4 * elements} bytes over 4 stored",
    ):
        load_checkpoint(path)
    torch.save(fake_checkpoint(), tmp_path / "good.pt")
    assert load_checkpoint(tmp_path / "good.pt")["iteration"] == 4  # an ordinary checkpoint loads
    # a large run's honest tensors (as many bytes stored as a copy takes) pass beyond the 1 GiB
    from racon_warp.learning import checkpoint as ckpt_module

    big = fake_checkpoint(discriminator={"net.0.weight": torch.zeros(1 << 10)})
    ckpt_module.MAX_CHECKPOINT_TENSOR_BYTES, saved = 1024, ckpt_module.MAX_CHECKPOINT_TENSOR_BYTES
    try:
        ckpt_module._check_tensor_bytes(big, "big")  # 4 KiB stored and copied, over a 1 KiB limit
        with pytest.raises(CheckpointError, match="more than the 1024 bytes"):
            ckpt_module._check_tensor_bytes(
                fake_checkpoint(discriminator={"net.0.weight": torch.zeros(1).expand(1 << 10)}), "views"
            )
    finally:
        ckpt_module.MAX_CHECKPOINT_TENSOR_BYTES = saved


def test_npz_budgets_are_on_the_expanded_size_checked_before_inflating(tmp_path, monkeypatch):
    """A small .npz whose deflated member declares 256 MiB of zeros (about 0.25 MiB on disk):
    refused before anything is inflated where that is more than the file kind's budget or the
    machine's memory, and read where it fits both (zeros compressing well is no offence)."""
    import zipfile

    import numpy as np

    from racon_warp import limits
    from racon_warp.errors import RaconError
    from racon_warp.fileio import files as io_module
    from racon_warp.fileio.files import read_npz

    zeros = tmp_path / "zeros.npz"
    header = np.lib.format.header_data_from_array_1_0(np.zeros(0, np.float32)) | {"shape": (64 << 20,)}
    with zipfile.ZipFile(zeros, "w", zipfile.ZIP_DEFLATED) as z:
        with z.open("keys.npy", "w", force_zip64=True) as f:
            np.lib.format.write_array_header_1_0(f, header)
            chunk = bytes(1 << 20)
            for _ in range(256):
                f.write(chunk)
    assert zeros.stat().st_size < 2 << 20
    inflated = []
    with monkeypatch.context() as m:
        m.setattr(io_module, "read_npy", lambda *a: inflated.append(a) or pytest.fail("a member was inflated"))
        with pytest.raises(
            RaconError,
            match=r"zeros.npz: declares 268435584 bytes of arrays, more than the 134217728 accepted for a AMASS motion \(MAX_AMASS_BYTES\)",
        ):
            read_npz(zeros, "AMASS motion", 128 << 20, "MAX_AMASS_BYTES")
        m.setattr(limits, "available_memory", lambda: 256 << 20)
        with pytest.raises(
            RaconError,
            match=r"zeros.npz: its 1 arrays would take 256 MiB, more than the 128 MiB this machine can give it",
        ):
            read_npz(zeros, "motion database")
    assert read_npz(zeros, "motion database")["keys"].shape == (64 << 20,)


def test_a_database_over_its_frame_budget_is_refused_naming_the_motion(monkeypatch):
    """Many motions, each within its own frame limit, cannot add up past MAX_DATABASE_FRAMES."""
    from racon_warp.motion import database as database_module
    from racon_warp.motion.database import MotionDatabase

    walk = load_motion(motion_file("deepmimic/humanoid3d_walk.txt")).resampled(30)
    monkeypatch.setattr(database_module, "MAX_DATABASE_FRAMES", int(2.5 * walk.num_frames))
    MotionDatabase.build("two", [walk, walk])
    with pytest.raises(
        MotionError,
        match=r"database 'three': .*humanoid3d_walk.* brings it to \d+ frames at 30 fps, more than the \d+ accepted \(MAX_DATABASE_FRAMES\)",
    ):
        MotionDatabase.build("three", [walk, walk, walk])
