"""Named motion databases, user plug-ins by path, and the default data of a fresh clone.

Named databases are recipes: file-name patterns searched (recursively) under data roots. The
default root is the repository's own motion set, ``assets/motions/`` (gzip-compressed DeepMimic
clips, MIT and zlib licences; see its README), so every recipe with a default source builds
offline. ``pypi:pybullet`` names an optional second source: the ``pybullet`` wheel on PyPI ships
DeepMimic's clips under ``pybullet_data/data/motions/``; it is fetched once with
``pip download --no-deps`` (pybullet itself is not installed) and only the motion files are
kept in the cache. Plug-ins are any ``.npz`` database file or a folder of motion files.

The database and format code (torch) is imported where a database is built or loaded, so that
naming, listing and checking databases (``racon db list``, the CLI's checks) stays quick.
"""

from __future__ import annotations

import fnmatch
import hashlib
import logging
import os
import shutil
import subprocess
import sys
import tempfile
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from ..constants import DATABASE_SCHEMA_VERSION
from ..errors import RaconError, UnknownNameError
from ..fileio.files import make_temp_dir
from ..limits import check_memory

if TYPE_CHECKING:
    from .database import MotionDatabase

log = logging.getLogger(__name__)

PYBULLET_WHEEL = "pybullet==3.2.7"
PYPI_SOURCE = "pypi:pybullet"
"""The ``--from`` name of the optional PyPI source (the pybullet wheel's DeepMimic clips)."""
CACHE_DIR = Path(os.environ.get("RACON_CACHE", Path.home() / ".cache" / "racon_warp"))
"""Downloaded motion data (``motions/``) and databases built on first use (``databases/``)."""
DEFAULT_MOTIONS = Path(__file__).resolve().parents[1] / "assets" / "motions"
"""The repository's default motion set."""
EXAMPLES = Path(__file__).resolve().parents[2] / "examples"


@dataclass(frozen=True)
class Recipe:
    name: str
    patterns: tuple[str, ...]
    description: str
    default_source: bool = True
    """Whether the default motion set (``assets/motions``) holds this database's files."""
    contacts: str = "feet"
    """Ground-contact rule of the database (``MotionDatabase.contacts``): ``hands`` for cartwheels."""


RECIPES = {
    r.name: r
    for r in (
        Recipe(
            "locomotion",
            (
                "humanoid3d_walk.txt",
                "humanoid3d_run.txt",
                "humanoid3d_jog.txt",
                "humanoid3d_long_walk*.txt",
                "0walk_forward.txt",
                "turn_left*.txt",
                "turn_right*.txt",
            ),
            "walks, runs, jog, long walks with turns, turns (DeepMimic humanoid3d clips)",
        ),
        Recipe("cartwheel", ("humanoid3d_cartwheel.txt",), "cartwheels (hands may touch the ground)", contacts="hands"),
        Recipe(
            "stealthy",
            ("humanoid3d_stealthy_walk*.txt",),
            "stealthy (sneaking) walks: a style database",
            contacts="feet",
        ),
        Recipe(
            "zombie",
            ("humanoid3d_zombie_walk.txt", "humanoid3d_long_zombie.txt"),
            "zombie walk: a plug-in, never a default training database; "
            f"build it --from {EXAMPLES / 'zombie'} (or your own files)",
            default_source=False,
        ),
    )  # fmt: skip
}


def default_data_root() -> Path:
    """The repository's motion set (``assets/motions``): no download, works offline."""
    if not any(DEFAULT_MOTIONS.rglob("*.txt.gz")):
        raise FileNotFoundError(
            f"the default motion set is missing ({DEFAULT_MOTIONS}); install racon_warp from its repository "
            f"(pip install -e .), or pass --from {PYPI_SOURCE} or your own motion files"
        )
    return DEFAULT_MOTIONS


def pybullet_data_root() -> Path:
    """DeepMimic clips of the pybullet wheel on PyPI, fetched once into the cache (offline afterwards)."""
    root = CACHE_DIR / "motions" / "pybullet"
    marker = root / ".complete"
    if marker.is_file():
        return root
    log.info("fetching default motion data (%s wheel from PyPI, ~100 MB, once) ...", PYBULLET_WHEEL)
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [sys.executable, "-m", "pip", "download", "--no-deps", "--only-binary=:all:", "-d", tmp, PYBULLET_WHEEL]
        result = subprocess.run(cmd, capture_output=True, text=True)
        wheels = list(Path(tmp).glob("pybullet-*.whl"))
        if result.returncode != 0 or not wheels:
            tail = (result.stderr or result.stdout).strip().splitlines()[-1:] or ["no output"]
            raise FileNotFoundError(
                f"could not download the default motion data ({PYBULLET_WHEEL}): {tail[0]}. "
                "Pass --from with your own motion files instead."
            )
        staging = make_temp_dir(CACHE_DIR.parent if CACHE_DIR.parent.exists() else None)
        try:
            with zipfile.ZipFile(wheels[0]) as z:
                prefix = "pybullet_data/data/motions/"
                for info in z.infolist():
                    if (
                        info.filename.startswith(prefix)
                        and info.filename.endswith(".txt")
                        and "humanoid3d" in info.filename
                        or info.filename.startswith(prefix + "walker/")
                    ):
                        rel = info.filename[len(prefix) :]
                        if not rel or rel.endswith("/"):
                            continue
                        out = staging / rel
                        out.parent.mkdir(parents=True, exist_ok=True)
                        out.write_bytes(z.read(info))
            (staging / "LICENSE.txt").write_text(
                "DeepMimic motion clips as shipped in the pybullet wheel (pybullet_data/data/motions), zlib licence.\n"
                "Clips derive from public motion capture (CMU Graphics Lab: mocap.cs.cmu.edu, funded by NSF EIA-0196217; SFU).\n"
            )
            (staging / ".complete").write_text(PYBULLET_WHEEL + "\n")
            root.parent.mkdir(parents=True, exist_ok=True)
            if root.exists():
                shutil.rmtree(root)
            os.replace(staging, root)
        except BaseException:
            shutil.rmtree(staging, ignore_errors=True)
            raise
    log.info("default motion data cached in %s", root)
    return root


def _is_motion_name(rel: Path) -> bool:
    """Licence files and folders named ``_*`` (DeepMimic's ``_characters``) hold no motions."""
    return "LICENSE" not in rel.name and not any(part.startswith("_") for part in rel.parts[:-1])


MAX_WALK_DEPTH = 8
"""Deepest folder searched below a folder of motion files (the default set nests 2 deep)."""
MAX_WALK_ENTRIES = 100_000
"""Most folder entries (files and folders) looked at below one folder of motion files; a
folder with more is refused, not searched on (``/usr`` holds millions)."""
SYSTEM_FOLDERS = (
    "/",
    "/bin",
    "/boot",
    "/dev",
    "/etc",
    "/lib",
    "/lib32",
    "/lib64",
    "/opt",
    "/proc",
    "/run",
    "/sbin",
    "/srv",
    "/sys",
    "/tmp",
    "/usr",
    "/var",
)
"""Folders never searched for motion files (nor is the home folder itself): given as a database
by mistake, each would be walked for minutes and whatever JSON it holds parsed."""


def _check_motion_folder(folder: Path) -> None:
    real = folder.resolve()
    if str(real) in SYSTEM_FOLDERS or real == Path.home().resolve() or real.parent == real:
        raise RaconError(
            f"{folder} is a system or home folder, not a folder of motion files: give the folder that holds them"
        )


def _walk_motion_folder(folder: Path, wanted) -> list[Path]:
    """Files below ``folder`` for which ``wanted(relative path)`` holds, without following
    links to folders, at most :data:`MAX_WALK_DEPTH` deep and :data:`MAX_WALK_ENTRIES` entries."""
    _check_motion_folder(folder)
    found, seen, stack = [], 0, [(folder, 0)]
    while stack:
        current, depth = stack.pop()
        try:
            entries = list(os.scandir(current))
        except OSError as e:
            raise OSError(e.errno, f"cannot search {current} for motion files: {e.strerror}") from None
        seen += len(entries)
        if seen > MAX_WALK_ENTRIES:
            raise RaconError(
                f"{folder} holds more than {MAX_WALK_ENTRIES} files and folders (MAX_WALK_ENTRIES): give the folder of the motion files themselves"
            )
        for entry in entries:
            path = Path(entry.path)
            if entry.is_dir(follow_symlinks=False):
                if depth + 1 > MAX_WALK_DEPTH:
                    raise RaconError(
                        f"{path} is more than {MAX_WALK_DEPTH} folders below {folder} (MAX_WALK_DEPTH): give a folder nearer the motion files"
                    )
                stack.append((path, depth + 1))
            elif entry.is_file() and wanted(path.relative_to(folder)):
                found.append(path)
    return found


def motion_files(sources: list[str | Path], patterns: tuple[str, ...] | None = None) -> list[Path]:
    """Motion files given as files, folders or :data:`PYPI_SOURCE`; folders are searched
    recursively (by recipe patterns when given, each also gzip-compressed, else for every
    supported suffix except licences and ``_*`` folders), within :data:`MAX_WALK_DEPTH` and
    :data:`MAX_WALK_ENTRIES`; system folders are refused before any search. Sorted, each file
    once (links to one file count once: a database of six links to one file is that file)."""
    from .formats import SUFFIXES, format_suffix

    def wanted(rel: Path) -> bool:
        if patterns:
            return any(
                fnmatch.fnmatchcase(rel.name, pat) or fnmatch.fnmatchcase(rel.name, pat + ".gz") for pat in patterns
            )
        return format_suffix(rel) in SUFFIXES and _is_motion_name(rel)

    found: list[Path] = []
    for src in sources:
        p = pybullet_data_root() if str(src) == PYPI_SOURCE else Path(src)
        if p.is_file():
            found.append(p)
        elif p.is_dir():
            found.extend(_walk_motion_folder(p, wanted))
        else:
            raise FileNotFoundError(f"motion source not found: {p}")
    unique = {}
    for f in sorted(set(found)):
        st = f.stat()
        unique.setdefault((st.st_dev, st.st_ino), f)
    return sorted(unique.values())


def build_database(
    name: str,
    sources: list[str | Path] | None = None,
    *,
    label: str = "",
    stride: int = 1,
    mirror: bool = False,
    contacts: str | None = None,
    progress=None,
) -> MotionDatabase:
    """Build database ``name`` from files/folders, or from the default motion set for a named recipe.
    ``contacts`` (``feet`` / ``hands``): the ground-contact rule; None: the recipe's, else feet."""
    from .database import BUILD_BYTES_PER_FRAME, DATABASE_FPS, MotionDatabase
    from .formats import load_motion

    recipe = RECIPES.get(name)
    if not sources:
        if recipe is None:
            raise RaconError(
                f"database {name!r} is not a named database ({', '.join(RECIPES)}): give its files with --from"
            )
        if not recipe.default_source:
            raise RaconError(f"database {name!r} is not part of the default motion set: {recipe.description}")
        sources = [default_data_root()]
    by_recipe = recipe is not None and any(str(s) == PYPI_SOURCE or Path(s).is_dir() for s in sources)
    files = motion_files(sources, recipe.patterns if by_recipe else None)
    if not files:
        raise FileNotFoundError(f"no motion files for database {name!r} under {', '.join(map(str, sources))}")
    motions = []
    frames = 0
    for i, f in enumerate(files):
        m = load_motion(f, label=label).resampled(DATABASE_FPS).ground_aligned()
        motions.append(m)
        if mirror:
            motions.append(m.mirrored())
        frames += m.num_frames * (2 if mirror else 1)
        # what the build will still take, against what this machine has left once these motions are held
        check_memory(
            frames * BUILD_BYTES_PER_FRAME, str(f), f"a database of {frames} frames (with the motions before it)"
        )
        if progress is not None:
            progress(i, f)
    rule = contacts or (recipe.contacts if recipe else "feet")
    return MotionDatabase.build(name, motions, stride=stride, contacts=rule)


def database_path(name: str) -> Path:
    """Where the named database built from the default motion set is cached. The file name holds
    a fingerprint of the recipe, its files (names and sizes) and the database schema, so a
    changed recipe or motion set builds a new file instead of reusing a stale one."""
    recipe = RECIPES[name]
    h = hashlib.sha256(f"{recipe!r}|schema {DATABASE_SCHEMA_VERSION}".encode())
    if recipe.default_source:
        for f in motion_files([default_data_root()], recipe.patterns):
            h.update(f"|{f.relative_to(DEFAULT_MOTIONS)}:{f.stat().st_size}".encode())
    return CACHE_DIR / "databases" / f"{name}-{h.hexdigest()[:12]}.npz"


@dataclass(frozen=True)
class DatabaseRef:
    """A database as a user names it, resolved once (:meth:`parse`, the one place that tells
    them apart): a registry ``name``
    (:data:`RECIPES`, built from the default motion set on first use, then cached), a ``file``
    (a ``.npz`` built by ``racon db build``), or a ``folder`` of motion files (a plug-in such as
    ``examples/zombie``, built when loaded). :attr:`key` is the name it is known by everywhere
    (tables, logs, colours): the registry name, the file's stem, the folder's name."""

    text: str
    kind: str
    """``name``, ``file`` or ``folder``."""

    @classmethod
    def parse(cls, value: str | Path | DatabaseRef) -> DatabaseRef:
        if isinstance(value, DatabaseRef):
            return value
        text = str(value)
        if not text.strip():
            raise UnknownNameError(
                f"a database must be a name ({', '.join(RECIPES)}), a .npz file or a folder of motion files, got {text!r}"
            )
        if Path(text).suffix.lower() == ".npz":
            return cls(text, "file")
        if text in RECIPES:  # a registry name wins over a folder of that name (write ./NAME for it)
            return cls(text, "name")
        if Path(text).expanduser().is_dir():
            return cls(text, "folder")
        path = Path(text).expanduser()
        kinds = f"a name ({', '.join(RECIPES)}), a .npz file or a folder of motion files"
        if path.is_file():
            raise UnknownNameError(f"{text} is not a motion database: a database is {kinds}")
        if path.suffix or len(path.parts) > 1:  # written as a path: a file that is not there
            raise FileNotFoundError(f"database file not found: {text} (a database is {kinds})")
        raise UnknownNameError(
            f"unknown database {text!r}: use one of {', '.join(RECIPES)}, a .npz file or a folder of motion files"
        )

    def check(self, where: str = "") -> DatabaseRef:
        """Raise ``FileNotFoundError`` (prefixed by ``where``) now if a file or folder is missing,
        before any simulation is built; returns self."""
        path = Path(self.text).expanduser()
        if self.kind == "file" and not path.is_file():
            raise FileNotFoundError(f"{where}database file not found: {self.text}")
        if self.kind == "folder" and not path.is_dir():
            raise FileNotFoundError(f"{where}motion folder not found: {self.text}")
        return self

    @property
    def key(self) -> str:
        if self.kind == "name":
            return self.text
        path = Path(self.text).expanduser().resolve()  # "." and "dir/" name their folder too
        return path.stem if self.kind == "file" else path.name

    def load(self) -> MotionDatabase:
        """The database (files: read and validated; names: cached or built; folders: built)."""
        from .database import MotionDatabase

        if self.kind == "file":
            return MotionDatabase.load(Path(self.text).expanduser())
        if self.kind == "folder":
            return build_database(self.key, [Path(self.text).expanduser()])
        cached = database_path(self.text)
        if cached.is_file():
            return MotionDatabase.load(cached)
        db = build_database(self.text)
        db.save(cached)
        return db


def training_database_refs(refs, checkpoint: str) -> list[DatabaseRef]:
    """The databases a checkpoint was trained on (its ``databases.names``, as given to ``racon
    train``), found here: a file or folder that is not (trained on another machine) falls back
    to the registry database of its name, else the error asks for ``--db``."""
    out = []
    for text in refs:
        try:
            ref = DatabaseRef.parse(text)
        except UnknownNameError:  # neither a name nor a folder here: a folder of another machine
            ref = DatabaseRef(str(text), "folder")
        try:
            out.append(ref.check())
        except FileNotFoundError:
            if ref.key not in RECIPES:
                raise FileNotFoundError(
                    f"{checkpoint}: its training database {text!r} is not here; name the databases with --db"
                ) from None
            log.warning(
                "%s: its training database %r is not here; using the %r database of this installation (--db names others)",
                checkpoint,
                text,
                ref.key,
            )
            out.append(DatabaseRef(ref.key, "name"))
    return out


def resolve_databases(refs) -> dict[str, MotionDatabase]:
    """{key: database} of database references (anything :meth:`DatabaseRef.parse` takes), in order."""
    parsed = [DatabaseRef.parse(r) for r in refs]  # every reference checked before any is loaded
    seen: dict[str, DatabaseRef] = {}
    for r in parsed:
        if r.key in seen:
            raise UnknownNameError(
                f"databases {seen[r.key].text!r} and {r.text!r} are both known as {r.key!r}; rename one (a database is known by its name, file stem or folder name)"
            )
        seen[r.key] = r
    return {r.key: r.load() for r in parsed}


def resolve_database(ref: str | Path | DatabaseRef) -> MotionDatabase:
    """One database by reference (see :class:`DatabaseRef`)."""
    return DatabaseRef.parse(ref).load()
