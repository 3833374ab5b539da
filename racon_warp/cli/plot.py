"""``racon plot``: a run's training curves as one PNG."""

from __future__ import annotations

from pathlib import Path

from .console import add_command


def cmd_plot(args) -> int:
    from ..export.plot import plot_run

    print(plot_run(args.run_dir, args.out, overwrite=args.overwrite))
    return 0


def add_plot_parser(sub, formatter) -> None:
    plot = add_command(
        sub, "plot", cmd_plot, formatter, help="training curves of a run folder to PNG",
        description="Draw reward terms, episode statistics, discriminator accuracy, losses and throughput of a run from "
        "RUN_DIR/metrics.jsonl and/or the TensorBoard event files in RUN_DIR/tensorboard.\n\n"
        "Example: racon plot runs/racon --out runs/racon/curves.png",
    )  # fmt: skip
    plot.add_argument("run_dir", type=Path, help="output folder of racon train")
    plot.add_argument("--out", type=Path, help="output .png (default: RUN_DIR/curves.png)")
    plot.add_argument("--overwrite", action="store_true", help="replace the output .png even if racon did not write it")
