"""Play scripts: timed gamepad commands and database switches that drive ``racon play`` and the
exporters.

A script is a JSON (or, with PyYAML installed, YAML) object::

    {"commands": [{"t": 0.0, "direction_deg": 0, "speed": 1.0},
                  {"t": 3.0, "db": "zombie"},
                  {"t": 4.0, "direction_deg": 90, "speed": 1.2}],
     "duration_s": 6.0}

- ``t`` [s] when the entry takes effect (>= 0, strictly increasing, at most one entry per
  control step of 1/30 s, at most :data:`~racon_warp.limits.MAX_SCRIPT_S`, an hour); an entry
  at time t applies from control step ``ceil(t * 30)`` on.
- ``direction_deg`` [deg] commanded direction in the world frame (0 = +x, 90 = +y), within
  +-:data:`~racon_warp.limits.MAX_DIRECTION_DEG`.
- ``speed`` [m/s] commanded speed, 0 <= speed <= :data:`MAX_SPEED`.
- ``db`` a database: a registered name (``locomotion``, ``cartwheel``, ...) or a path to a
  ``.npz`` plug-in (relative paths are tried from the working directory, then from the script's
  folder); from their next retrieval on, the characters search it.
- ``duration_s`` (optional, top level) [s] how long the script plays, at most
  :data:`~racon_warp.limits.MAX_SCRIPT_S`; default: the last entry's ``t`` plus
  :data:`DEFAULT_TAIL_S`.

Every entry sets at least one of ``direction_deg``, ``speed``, ``db``; values not set carry over
from earlier entries. Before the first entry that sets them the command is direction 0 deg,
speed 0 m/s (standing). Entries are numbered from 0 in error messages
(``racon: error: FILE: entry K: ...``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import RaconError, UnknownNameError
from ..fileio.files import read_json
from ..limits import MAX_DIRECTION_DEG, MAX_SCRIPT_S, Limit, brief_value, cut, reading
from ..motion.registry import DatabaseRef

MAX_SPEED = 20.0
"""Largest accepted commanded speed [m/s] (the paper's extreme switch goes to 8 m/s)."""
_MAX_SPEED = Limit("MAX_SPEED", MAX_SPEED, "m/s")
DEFAULT_TAIL_S = 2.0
"""Seconds played after the last entry when the script gives no ``duration_s``."""
from ..constants import CONTROL_HZ  # noqa: E402  (scripts are sampled at the control rate)

_ENTRY_KEYS = ("t", "direction_deg", "speed", "db")
_TOP_KEYS = ("commands", "duration_s")


class ScriptError(RaconError):
    """A malformed play script; the message starts with the file (and entry) at fault."""


@dataclass(frozen=True)
class ScriptEntry:
    """One timed entry of a :class:`PlayScript`; ``None`` fields leave the value unchanged."""

    t: float
    """Time the entry takes effect [s]."""
    direction_deg: float | None = None
    """Commanded direction in the world frame [deg], 0 = +x, 90 = +y."""
    speed: float | None = None
    """Commanded speed [m/s]."""
    db: str | None = None
    """Database to switch to: a registered name, or a ``.npz`` path resolved by :func:`load_script`."""


@dataclass(frozen=True)
class CommandTrack:
    """A script sampled at the control rate: what to command at each control step."""

    direction: np.ndarray
    """Commanded unit direction, world frame, float32 (num_steps, 2)."""
    speed: np.ndarray
    """Commanded speed [m/s], float32 (num_steps,)."""
    switches: dict[int, str]
    """Control step -> database to switch to from that step on."""

    @property
    def num_steps(self) -> int:
        return len(self.speed)


@dataclass(frozen=True)
class PlayScript:
    """A validated play script (see the module docstring for the format)."""

    entries: tuple[ScriptEntry, ...]
    duration_s: float
    """Seconds the script plays [s]."""
    source: str = "<script>"
    """Where the script came from (for messages)."""

    @property
    def databases(self) -> tuple[str, ...]:
        """Databases the script switches to, in order of first use."""
        return tuple(dict.fromkeys(e.db for e in self.entries if e.db is not None))

    def num_steps(self, fps: float = CONTROL_HZ) -> int:
        """Control steps covered by :attr:`duration_s`."""
        return max(1, int(math.ceil(self.duration_s * fps - 1e-9)))

    def track(self, num_steps: int | None = None, fps: float = CONTROL_HZ) -> CommandTrack:
        """Sample the script at ``fps`` for ``num_steps`` steps (default: its duration)."""
        n = self.num_steps(fps) if num_steps is None else num_steps
        if n <= 0:
            raise RaconError(f"num_steps must be > 0, got {n}")
        angle = np.zeros(n, np.float64)
        speed = np.zeros(n, np.float32)
        switches: dict[int, str] = {}
        for e in self.entries:
            step = entry_step(e.t, fps)
            if step >= n:
                break
            if e.direction_deg is not None:
                angle[step:] = math.radians(e.direction_deg)
            if e.speed is not None:
                speed[step:] = e.speed
            if e.db is not None:
                switches[step] = e.db
        direction = np.stack([np.cos(angle), np.sin(angle)], axis=1).astype(np.float32)
        return CommandTrack(direction=direction, speed=speed, switches=switches)


def entry_step(t: float, fps: float = CONTROL_HZ) -> int:
    """The first control step at or after time ``t`` [s]."""
    return int(math.ceil(t * fps - 1e-6))


def _number(value, what: str, limit: Limit, low: float) -> float:
    """``value`` as a float when it is a number in [``low``, ``limit``]: checked before any
    arithmetic (an integer of 400 digits overflows a float, 1e308 s overflows a step count)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise RaconError(f"{what} must be a number, got {brief_value(value)}")
    if not limit.ok(value, low):
        raise RaconError(f"{what} must be {limit.span(low)}, got {brief_value(value)}")
    return float(value)


def _resolve_db(value, folder: Path | None) -> str:
    """A script's ``db``: a database name as it is, or a path (a .npz file, a folder of motion
    files) found beside the script first: a script and its databases move together, wherever it
    is run from. Names are checked when the databases load (they may be loaded ones)."""
    if not isinstance(value, str) or not value.strip():
        raise RaconError(
            f"'db' must be a database name, a .npz file or a folder of motion files, got {brief_value(value)}"
        )
    path = Path(value).expanduser()
    candidates = [path] if path.is_absolute() or folder is None else [folder / path, path]
    for c in candidates:
        if c.is_file() or c.is_dir():
            return str(c)
    try:
        if DatabaseRef.parse(value).kind == "name":
            return value
    except UnknownNameError:
        return value  # maybe a loaded database's name: checked when the databases load
    raise RaconError(
        f"database file not found: {value}"
        + (f" (looked in {folder} and the working directory)" if folder is not None and not path.is_absolute() else "")
    )


def parse_script(data, source: str = "<script>", folder: Path | None = None) -> PlayScript:
    """Validate a script already decoded from JSON/YAML. Raises :class:`ScriptError`."""
    if not isinstance(data, dict):
        raise ScriptError(
            f"{source}: a play script must be an object with a 'commands' list, got {type(data).__name__}"
        )
    if len(data) > len(_TOP_KEYS) * 4:
        raise ScriptError(f"{source}: {len(data)} top-level keys; allowed: {', '.join(_TOP_KEYS)}")
    unknown = sorted(set(data) - set(_TOP_KEYS))
    if unknown:
        raise ScriptError(
            f"{source}: unknown top-level key(s) {cut(', '.join(map(repr, unknown)))}; allowed: {', '.join(_TOP_KEYS)}"
        )
    commands = data.get("commands")
    if not isinstance(commands, list) or not commands:
        raise ScriptError(f"{source}: 'commands' must be a non-empty list, got {brief_value(commands)}")
    most = int(MAX_SCRIPT_S.value * CONTROL_HZ) + 1  # one entry per control step at most
    if len(commands) > most:
        raise ScriptError(
            f"{source}: 'commands' holds {len(commands)} entries, more than one per control step of {MAX_SCRIPT_S.value} s ({most}, {MAX_SCRIPT_S.name})"
        )
    entries: list[ScriptEntry] = []
    for k, raw in enumerate(commands):
        try:
            entries.append(_parse_entry(raw, entries[-1] if entries else None, folder))
        except ValueError as e:
            raise ScriptError(f"{source}: entry {k}: {e}") from None
    last_t = entries[-1].t
    if "duration_s" in data:
        try:
            duration = _number(data["duration_s"], "'duration_s'", MAX_SCRIPT_S, 0)
        except ValueError as e:
            raise ScriptError(f"{source}: {e}") from None
        if duration <= last_t:
            raise ScriptError(f"{source}: 'duration_s' ({duration} s) must be after the last entry's t ({last_t} s)")
    else:
        duration = last_t + DEFAULT_TAIL_S
    return PlayScript(entries=tuple(entries), duration_s=duration, source=source)


def _parse_entry(raw, previous: ScriptEntry | None, folder: Path | None) -> ScriptEntry:
    if not isinstance(raw, dict):
        raise RaconError(
            f'must be an object like {{"t": 0.0, "direction_deg": 0, "speed": 1.0}}, got {brief_value(raw)}'
        )
    unknown = sorted(set(raw) - set(_ENTRY_KEYS))
    if unknown:
        raise RaconError(f"unknown key(s) {cut(', '.join(map(repr, unknown)))}; allowed: {', '.join(_ENTRY_KEYS)}")
    if "t" not in raw:
        raise RaconError("missing 't' (seconds)")
    t = _number(raw["t"], "'t'", MAX_SCRIPT_S, 0)
    if previous is not None:
        if t <= previous.t:
            raise RaconError(f"'t' must increase: {t} s is not after the previous entry's {previous.t} s")
        if entry_step(t) == entry_step(previous.t):
            raise RaconError(
                f"'t' = {t} s falls on the same control step (1/{CONTROL_HZ:.0f} s) as the previous entry's {previous.t} s"
            )
    if not any(k in raw for k in ("direction_deg", "speed", "db")):
        raise RaconError("sets nothing: give at least one of 'direction_deg', 'speed', 'db'")
    direction = (
        _number(raw["direction_deg"], "'direction_deg'", MAX_DIRECTION_DEG, -MAX_DIRECTION_DEG.value)
        if "direction_deg" in raw
        else None
    )
    speed = _number(raw["speed"], "'speed'", _MAX_SPEED, 0) if "speed" in raw else None
    db = _resolve_db(raw["db"], folder) if "db" in raw else None
    return ScriptEntry(t=t, direction_deg=direction, speed=speed, db=db)


def load_script(path: str | Path) -> PlayScript:
    """Read and validate a play script (``.json``; ``.yaml``/``.yml`` with PyYAML installed).

    Raises ``FileNotFoundError`` for a missing file and :class:`ScriptError` (a ``RaconError``)
    naming the file and entry for anything malformed.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"play script not found: {path}")
    with reading(path):
        return _load_script(path)


def _load_script(path: Path) -> PlayScript:
    if path.suffix.lower() not in (".yaml", ".yml"):
        return parse_script(read_json(path, "play script", ScriptError), source=str(path), folder=path.parent)
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as e:
        raise ScriptError(f"{path}: not a text file (play script expected; byte {e.start} is not UTF-8)") from None
    try:
        import yaml
    except ImportError:
        raise ScriptError(f"{path}: YAML scripts need PyYAML (pip install pyyaml); JSON works without it") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise ScriptError(f"{path}: not valid YAML ({str(e)[:200]})") from None
    except RecursionError:
        raise ScriptError(f"{path}: not valid YAML (nested too deeply)") from None
    return parse_script(data, source=str(path), folder=path.parent)
