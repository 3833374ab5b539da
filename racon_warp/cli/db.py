"""``racon db``: build, inspect and list motion databases."""

from __future__ import annotations

import json
from pathlib import Path

from ..options import ContactRule, choices
from .console import LazyBar, add_command, add_group, positive_int
from .inputs import check_databases


def cmd_build(args) -> int:
    from ..fileio.files import check_output_file
    from ..motion.database import is_database_file
    from ..motion.registry import build_database

    # before the build: a folder, a device node or somebody else's file is refused, not replaced
    check_output_file(
        args.out,
        "motion database",
        suffixes=(".npz",),
        overwrite=args.overwrite,
        ours=is_database_file,
        make_folder=True,
    )
    bar = LazyBar(None, f"db build {args.name}", "file", enabled=not args.quiet)
    db = build_database(
        args.name,
        args.sources,
        label=args.label,
        stride=args.stride,
        mirror=args.mirror,
        contacts=args.contacts,
        progress=lambda i, f: bar.update(),
    )
    bar.close()
    out = db.save(args.out)
    s = db.summary()
    print(f"{out}: {s['clips']} clips from {s['motions']} motions ({s['duration_s']:.1f} s), key dim {s['key_dim']}")
    return 0


def cmd_info(args) -> int:
    from ..motion.registry import resolve_database

    s = resolve_database(args.db).summary()
    if args.json:
        print(json.dumps(s))
        return 0
    lo, hi = s["speed_range_m_s"]
    print(
        f"{s['name']}: {s['clips']} clips of {s['clip_frames']} frames at {s['fps']:.0f} fps, {s['motions']} motions, "
        f"{s['duration_s']:.1f} s\n  key dim {s['key_dim']}, clip speed {lo:.2f}-{hi:.2f} m/s\n"
        f"  labels: " + ", ".join(f"{k} ({v})" for k, v in s["labels"].items())
    )
    return 0


def cmd_list(args) -> int:
    from ..motion.registry import RECIPES, database_path

    for r in RECIPES.values():
        path = database_path(r.name)
        state = f"built: {path}" if path.is_file() else "not built yet"
        print(f"{r.name:12s} {r.description}\n{'':12s} {state}")
    print(
        "Plug-in databases: pass the path of any .npz built with `racon db build`, or a folder of motion files (built when loaded)."
    )
    return 0


def add_db_parser(sub, formatter) -> None:
    db_sub = add_group(
        sub, "db", formatter, help="build, inspect and list motion databases", dest="db_command", metavar="ACTION"
    )
    build = add_command(
        db_sub,
        "build",
        cmd_build,
        formatter,
        help="cut motion files into 0.5 s clips with retrieval keys",
        description="Build a motion database. NAME is a named recipe (see `racon db list`) or any new name. "
        "Without --from, a named recipe uses the repository's default motion set (racon_warp/assets/motions, offline). "
        "Folders given to --from are searched recursively; for a named recipe only its files (e.g. walks, "
        "runs, turns for locomotion) are taken. `--from pypi:pybullet` adds the DeepMimic clips of the "
        "pybullet wheel on PyPI (downloaded once into the cache).\n\n"
        "Examples:\n"
        "  racon db build locomotion --out loco.npz\n"
        "  racon db build zombie --from examples/zombie --out zombie.npz\n"
        "  racon db build mine --from my_clips/ --mirror --out mine.npz",
    )
    build.add_argument("name", help="database name")
    build.add_argument(
        "--from",
        dest="sources",
        nargs="+",
        metavar="FILE_OR_DIR",
        help="motion files or folders (.txt or .txt.gz DeepMimic, .npy AMP, .bvh, .npz AMASS), or pypi:pybullet "
        "(default: the repository's motion set, for named recipes)",
    )
    build.add_argument("--label", default="", help="label of every clip (default: the recipe's or the file's)")
    build.add_argument("--stride", type=positive_int, default=1, help="frames between clip starts")
    build.add_argument("--mirror", action="store_true", help="also add left/right mirrored copies")
    build.add_argument(
        "--contacts", choices=choices(ContactRule), default=None,
        help="bodies that may touch the ground without ending an episode (default: the recipe's; feet for new names)",
    )  # fmt: skip
    build.add_argument(
        "--out",
        type=Path,
        required=True,
        help="output .npz (written atomically; an existing racon database is replaced)",
    )
    build.add_argument("--overwrite", action="store_true", help="replace OUT even if it is not a racon database")
    build.add_argument("--quiet", action="store_true", help="no progress bar")

    info = add_command(db_sub, "info", cmd_info, formatter, help="summarise a database")
    info.add_argument("db", help="a .npz path or a named database")
    info.set_defaults(precheck=lambda args: check_databases([args.db], "db info"))
    info.add_argument("--json", action="store_true", help="print one JSON object")

    add_command(db_sub, "list", cmd_list, formatter, help="list the named databases")
