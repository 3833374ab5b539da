"""``racon export``: policies (TorchScript, ONNX), compact checkpoints, USD stages and videos.

Everything checkable (output path, script, checkpoint, databases) is checked before any
simulation starts, so bad input ends in one ``racon: error:`` line, exit status 2, and no
output file.
"""

from __future__ import annotations

from pathlib import Path

from .console import add_group, positive_int
from .inputs import check_exported
from .play import _add_play_command, _load_script, _play_rollout, _progress


def cmd_export(args) -> int:
    from ..errors import RaconError
    from ..fileio.files import check_output_file
    from ..fileio.marks import written_by_racon
    from ..learning.policy import export_policies, load_policy, policy_files

    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise RaconError(f"--out {out} exists and is not a folder")
    policy = load_policy(args.checkpoint)
    for name in policy_files(
        policy, onnx=not args.no_onnx
    ):  # before anything is written: none of them replaced unasked
        check_output_file(out / name, "policy", overwrite=args.overwrite, make_folder=True, ours=written_by_racon)
    for path in export_policies(policy, args.out, onnx=not args.no_onnx):
        print(path)
    return 0


def cmd_export_checkpoint(args) -> int:
    from ..errors import RaconError
    from ..fileio.files import check_output_file
    from ..fileio.marks import MARK, MARK_KEY, written_by_racon
    from ..learning.checkpoint import (
        checkpoint_file,
        compact_checkpoint,
        load_checkpoint,
        save_checkpoint,
    )

    out = check_output_file(
        args.out, "checkpoint", suffixes=(".pt",), overwrite=args.overwrite, ours=written_by_racon
    )  # an earlier compact export is replaced; a training checkpoint (no mark) only with --overwrite
    source = checkpoint_file(args.checkpoint)
    if out.resolve() == source.resolve():
        raise RaconError(f"--out {out} is the checkpoint being compacted: write the compact form to another file")
    ckpt = load_checkpoint(source)
    path = save_checkpoint({**compact_checkpoint(ckpt), MARK_KEY: MARK}, out, keep_last=None)
    print(
        f"{path} ({path.stat().st_size / 1e6:.1f} MB, iteration {ckpt['iteration']}, config {ckpt['config']['name']!r})"
    )
    return 0


def cmd_export_usd(args) -> int:
    from ..export.usd import SUFFIXES, write_usd
    from ..fileio.files import check_output_file
    from ..fileio.marks import written_by_racon

    check_output_file(args.out, "USD", suffixes=SUFFIXES, overwrite=args.overwrite, ours=written_by_racon)
    script = _load_script(args.script)
    session, _ = _play_rollout(args, script, args.frames, "export usd")
    out = write_usd(session.trajectory(), args.out, spacing=args.spacing)
    print(f"{out}: {session.step_count} frames at 30 fps, {session.num_envs} character(s) with ghosts")
    return 0


def cmd_export_video(args) -> int:
    import time

    from ..export.video import (
        VideoConfig,
        check_video_path,
        render_trajectory,
        write_video,
    )

    check_video_path(args.out, overwrite=args.overwrite)
    config = VideoConfig(
        width=args.width, height=args.height, shadows=not args.no_shadows, max_stick_speed=args.max_speed
    )
    script = _load_script(args.script)
    session, stepped_s = _play_rollout(args, script, args.frames, "simulate")
    t1 = time.perf_counter()
    trajectory = session.trajectory()
    bar, tick = _progress(trajectory.num_steps, "render", not args.quiet)
    frames = render_trajectory(trajectory, config, progress=tick)
    bar.close()
    out = write_video(frames, args.out, trajectory.fps)
    t2 = time.perf_counter()
    print(
        f"{out}: {len(frames)} frames ({len(frames) / trajectory.fps:.1f} s) at {args.width}x{args.height}; {session.step_count} steps simulated in {stepped_s:.1f} s, rendered and written in {t2 - t1:.1f} s"
    )
    return 0


def add_export_parser(sub, formatter) -> None:
    export_sub = add_group(
        sub,
        "export",
        formatter,
        help="export trained policies, checkpoints, USD stages and videos",
        dest="export_what",
        metavar="WHAT",
    )
    policy = export_sub.add_parser(
        "policy", help="TorchScript and ONNX of the controller and retriever (ase: the steering policy, steering.*)", formatter_class=formatter,
    )  # fmt: skip
    policy.add_argument("checkpoint", help="a model_*.pt from racon train, or its run folder (the newest)")
    policy.add_argument("--out", required=True, help="output folder")
    policy.add_argument("--no-onnx", action="store_true", help="TorchScript only")
    policy.add_argument(
        "--overwrite",
        action="store_true",
        help="replace policy files in OUT that racon did not write (its own are replaced anyway)",
    )
    policy.set_defaults(func=cmd_export, precheck=check_exported)
    compact = export_sub.add_parser(
        "checkpoint", help="the compact checkpoint: weights and normalisers only (play, eval, export, resume)",
        description="Write the compact form of a checkpoint: the networks, normalisers, configuration and retrieval statistics, "
        "without optimiser moments, environment state, random generators or discriminator replay (about a third of the size). "
        "Everything that reads a checkpoint reads it; `racon train --resume` continues from it with new optimiser moments, "
        "fresh environments and an empty replay.\n\n"
        "Example:\n  racon export checkpoint runs/loco/model_last.pt --out checkpoints/locomotion/model.pt --overwrite",
        formatter_class=formatter,
    )  # fmt: skip
    compact.add_argument("checkpoint", help="a model_*.pt from racon train, or its run folder (the newest)")
    compact.add_argument("--out", required=True, help="the compact checkpoint file to write")
    compact.add_argument(
        "--overwrite",
        action="store_true",
        help="replace OUT if racon did not write it (a compact checkpoint it wrote is replaced anyway)",
    )
    compact.set_defaults(func=cmd_export_checkpoint, precheck=check_exported)

    usd = _add_play_command(
        export_sub, "usd", cmd_export_usd, formatter, frames="frames (control steps) to export", out=".usd, .usda or .usdc",
        help="a time-sampled USD stage of a scripted rollout",
        what="Play the script and write a USD stage (30 fps, z up, metres): the bodies as the MJCF's spheres, capsules "
        "and boxes, the retrieved reference as a translucent ghost, the database as display colour, and the clip id "
        "and database per frame as custom attributes (racon:clipId, racon:database).",
        example="export usd runs/racon/model_last.pt --script examples/demo.json --frames 300 --out demo.usda",
    )  # fmt: skip
    usd.add_argument(
        "--spacing",
        type=float,
        default=0.0,
        help="shift character e by e * SPACING m along y for viewing (0: the simulation's coordinates, where all share the origin)",
    )

    video = _add_play_command(
        export_sub, "video", cmd_export_video, formatter, frames="frames to film", out=".gif or .mp4",
        help="a headless GIF/MP4 of a scripted rollout (ray-traced on CPU or GPU)",
        what="Play the script and film the first character with Newton's ray-traced sensor camera, the ghost of the "
        "retrieved reference, and an overlay of the command stick and the active database. MP4 needs ffmpeg "
        "(pip install imageio-ffmpeg).",
        example="export video runs/racon/model_last.pt --script examples/demo.json --out demo.gif",
    )  # fmt: skip
    video.add_argument("--width", type=positive_int, default=320, help="image width [px], even")
    video.add_argument("--height", type=positive_int, default=240, help="image height [px], even")
    video.add_argument("--no-shadows", action="store_true", help="skip ray-traced shadows (faster)")
