"""Every output carries racon's mark: a rerun of a command (or of the README's tour) replaces
racon's own earlier file without --overwrite, while a file racon did not write still needs it."""

import json
from pathlib import Path

import numpy as np
import pytest

from racon_warp.errors import RaconError
from racon_warp.fileio.files import check_output_file
from racon_warp.fileio.marks import MARK, written_by_racon


def refused_without_overwrite(path, what="output"):
    with pytest.raises(RaconError, match="is not a .* written by racon; pass --overwrite"):
        check_output_file(path, what, overwrite=False, ours=written_by_racon)


def test_a_plot_is_replaced_by_the_next_plot_but_a_foreign_png_is_not(tmp_path):
    from PIL import Image

    from racon_warp.export.plot import plot_run

    run = tmp_path / "run"
    run.mkdir()
    (run / "metrics.jsonl").write_text(
        "".join(json.dumps({"iteration": it, "reward/r_g": 0.1 * it}) + "\n" for it in range(1, 4))
    )
    out = plot_run(run, overwrite=False)
    assert written_by_racon(out) and plot_run(run, overwrite=False) == out  # racon plot, twice
    Image.new("RGB", (8, 8)).save(out, pnginfo=None)  # somebody's picture under the same name
    assert not written_by_racon(out)
    with pytest.raises(RaconError, match="curves.png exists and is not a plot written by racon; pass --overwrite"):
        plot_run(run, overwrite=False)


def test_videos_carry_the_mark(tmp_path):
    from PIL import Image

    from racon_warp.export.video import check_video_path, ffmpeg_executable, write_video

    frames = [np.full((32, 48, 3), 40 * k, np.uint8) for k in range(3)]
    suffixes = [".gif"] + ([".mp4"] if ffmpeg_executable() is not None else [])
    for suffix in suffixes:
        path = write_video(frames, tmp_path / f"demo{suffix}", 30.0)
        assert written_by_racon(path) and check_video_path(path, overwrite=False) == path
    foreign = tmp_path / "theirs.gif"
    Image.new("P", (8, 8)).save(foreign)
    with pytest.raises(RaconError, match="is not a video written by racon; pass --overwrite"):
        check_video_path(foreign, overwrite=False)


def test_retrieval_logs_and_eval_reports_are_recognised_by_their_format(tmp_path):
    log = tmp_path / "retrievals.jsonl"
    log.write_text(
        '{"step": 0, "t": 0.0, "env": 0, "clip": 12, "database": "loco"}\n{"step": 14, "t": 0.4667, "env": 0, "clip": 3, "database": "zombie"}\n'
    )
    assert written_by_racon(log)
    for text in ("", "my notes\n", '{"step": 0}\n', "[1, 2]\n"):
        log.write_text(text)
        refused_without_overwrite(log)
    report = tmp_path / "eval.json"
    report.write_text(json.dumps({"suite": "in-range", "written_by": MARK}))
    assert written_by_racon(report)
    report.write_text(json.dumps({"suite": "in-range"}))
    refused_without_overwrite(report)
    table = tmp_path / "eval.md"
    table.write_text("# racon eval: suite `in-range`, 10 s, N = 64, seed 0, device cpu\n")
    assert written_by_racon(table)
    table.write_text("# My evaluation notes\n")
    refused_without_overwrite(table)


def test_a_mark_across_a_read_boundary_is_found(tmp_path, monkeypatch):
    from racon_warp.fileio import marks

    monkeypatch.setattr(marks, "_SCAN_CHUNK", 7)
    path = tmp_path / "stage.usdc"
    path.write_bytes(b"PXR-USDC" + bytes(5) + MARK.encode() + bytes(40))
    assert written_by_racon(path)
    path.write_bytes(b"PXR-USDC" + bytes(60))
    assert not written_by_racon(path)


CHECKPOINT = Path(__file__).resolve().parents[2] / "checkpoints" / "locomotion" / "model.pt"


@pytest.mark.slow  # two ONNX exports
@pytest.mark.filterwarnings("ignore:`torch.jit.script` is deprecated:DeprecationWarning")  # somebody's file, made here
@pytest.mark.skipif(not CHECKPOINT.exists(), reason="no campaign checkpoint committed yet")
def test_exported_policies_and_compact_checkpoints_are_replaced_by_the_next_export_only(tmp_path, capsys):
    """``racon export policy`` (TorchScript and ONNX) and ``export checkpoint`` run twice into the
    same place without --overwrite; somebody's TorchScript file, or a training checkpoint (which
    carries no mark), under an output's name is refused, and left as it was."""
    import torch

    from racon_warp.cli import main

    out = tmp_path / "policy"
    for _ in range(2):
        assert main(["export", "policy", str(CHECKPOINT), "--out", str(out)]) == 0
    written = sorted(p.name for p in out.iterdir())
    assert written == ["controller.onnx", "controller.pt", "retriever.onnx", "retriever.pt"]
    assert all(written_by_racon(out / name) for name in written)
    theirs = torch.jit.script(torch.nn.Linear(2, 2))
    theirs.save(str(out / "retriever.pt"))
    before = (out / "retriever.pt").read_bytes()
    capsys.readouterr()
    assert main(["export", "policy", str(CHECKPOINT), "--out", str(out)]) == 2
    assert "retriever.pt exists and is not a policy written by racon; pass --overwrite" in capsys.readouterr().err
    assert (out / "retriever.pt").read_bytes() == before

    compact = tmp_path / "model.pt"
    for _ in range(2):
        assert main(["export", "checkpoint", str(CHECKPOINT), "--out", str(compact)]) == 0
    assert written_by_racon(compact) and not written_by_racon(CHECKPOINT)  # the campaign's predates the mark
    training = tmp_path / "training.pt"
    training.write_bytes(CHECKPOINT.read_bytes())
    capsys.readouterr()
    assert main(["export", "checkpoint", str(compact), "--out", str(training)]) == 2
    assert "is not a checkpoint written by racon; pass --overwrite" in capsys.readouterr().err
    assert training.read_bytes() == CHECKPOINT.read_bytes()


def test_a_torch_file_that_only_mentions_the_mark_or_cannot_be_read_is_not_racons(tmp_path):
    """The mark of a checkpoint is the key written_by holding it, not its text anywhere; a
    damaged, compressed or encrypted archive is not racon's (and raises nothing)."""
    import zipfile

    import torch

    torch.save({"note": f"this file was not {MARK} at all"}, tmp_path / "theirs.pt")
    torch.save({"iteration": 3, "written_by": MARK}, tmp_path / "ours.pt")
    assert not written_by_racon(tmp_path / "theirs.pt") and written_by_racon(tmp_path / "ours.pt")
    with zipfile.ZipFile(tmp_path / "packed.pt", "w", compression=zipfile.ZIP_DEFLATED) as z:
        z.writestr("archive/data.pkl", (tmp_path / "ours.pt").read_bytes())
    damaged = bytearray((tmp_path / "packed.pt").read_bytes())
    damaged[45:60] = b"\xff" * 15
    (tmp_path / "packed.pt").write_bytes(bytes(damaged))
    (tmp_path / "cut.pt").write_bytes((tmp_path / "ours.pt").read_bytes()[:200])
    for name in ("packed.pt", "cut.pt"):
        assert not written_by_racon(tmp_path / name)
        refused_without_overwrite(tmp_path / name)
