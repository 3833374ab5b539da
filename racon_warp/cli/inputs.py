"""Checks of a command's input files that need neither Warp nor torch, run by ``racon`` before
either starts (their import takes seconds; a typo should be answered at once).

Each check refuses only what the full readers would refuse too (a missing checkpoint, a file no
``torch.save`` wrote, an unknown database name, a missing or malformed play script); everything
a cheap look cannot settle is left to them. A command opts in with
``parser.set_defaults(precheck=...)``: a function of the parsed arguments that raises a
:class:`~racon_warp.errors.RaconError` (or ``FileNotFoundError``) naming the file or argument.
"""

from __future__ import annotations

import zipfile
from pathlib import Path

from ..errors import RaconError


def check_checkpoint_path(text: str | Path) -> None:
    """A checkpoint argument: an existing file that is a zip archive with one ``<name>/data.pkl``
    (what ``torch.save`` writes), or a folder holding ``model_*.pt`` files (a run folder)."""
    path = Path(text)
    if path.is_dir():
        if not any(path.glob("model_*.pt")):
            raise RaconError(f"no checkpoint in {path} (no model_*.pt; a run folder is the --out of racon train)")
        return
    if not path.exists():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    with open(path, "rb") as f:
        if f.read(2) == b"\x80\x02":  # a legacy (pre-zip) torch file: the full reader says what to do with it
            return
    try:
        with zipfile.ZipFile(path) as archive:
            pickles = [n for n in archive.namelist() if n.endswith("/data.pkl") and n.count("/") == 1]
    except (zipfile.BadZipFile, OSError, ValueError):
        raise RaconError(f"{path}: not a racon checkpoint (not a file written by torch.save)") from None
    if len(pickles) != 1:
        raise RaconError(f"{path}: not a racon checkpoint (a zip file, but not one written by torch.save)")


def check_databases(values, where: str) -> None:
    """Database arguments (``--db``, ``--databases``): each a registry name, an existing ``.npz``
    file or an existing folder of motion files; ``where`` prefixes the message."""
    from ..motion.registry import DatabaseRef

    for value in values or ():
        ref = DatabaseRef.parse(value)
        ref.check(f"{where}: ")


def check_script(path: Path | None) -> None:
    """A play script: readable and well-formed (its databases are checked when they are loaded)."""
    if path is not None:
        from ..rollout.script import load_script

        load_script(path)


def check_played(args) -> None:
    """``racon play`` and ``racon export usd/video``: --script, the checkpoint and --db."""
    if getattr(args, "web", False):
        from ..export.web import check_web_available

        check_web_available()
    check_script(args.script)
    check_checkpoint_path(args.checkpoint)
    check_databases(args.db, "--db")


def check_evaluated(args) -> None:
    """``racon eval`` and ``racon results``: every checkpoint and --db."""
    for path in args.checkpoints:
        check_checkpoint_path(path)
    check_databases(args.db, "--db")


def check_exported(args) -> None:
    """``racon export policy`` and ``export checkpoint``: the checkpoint."""
    check_checkpoint_path(args.checkpoint)
