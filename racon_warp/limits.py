"""What a file may ask for: the named limits on every size, count, duration and rate read from
a file made by others (checkpoints, their configurations, play scripts, motion files,
databases), and the check that names the file, the field and the limit.

Each limit is derived from what a machine can hold or what the product does, not from a format
(a format allows any integer): the widths of the networks from what one layer and its Adam
moments take, the episode and script lengths from what a rollout of them stores, the counters
from torch's int64. A value is checked before it is used; nothing is allocated from it first.
Memory that a value asks for is checked against the memory the machine has
(:func:`check_memory`), so a small file cannot drive a process into gigabytes before it is
refused. The limits of a format's own encoding (pickle depth and values, archive and tensor
bytes, frames per motion and per database) stay beside the readers that enforce them.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

from .errors import RaconError

MAX_MESSAGE_CHARS = 400
"""Longest error line ``racon`` prints [characters]: a value quoted from a file is elided
(:func:`brief_value`), and a longer message is cut in its middle, keeping the file it names."""


def brief_value(value, width: int = 60) -> str:
    """``value`` as it reads in a message, at most about ``width`` characters: an integer of
    many digits by its digit count, anything else ``repr`` cut with an ellipsis."""
    if type(value) is int and abs(value) >= 10**18:
        return f"a {len(str(abs(value))) if abs(value) < 10**4000 else 'more-than-4000'}-digit integer"
    text = repr(value)
    return text if len(text) <= width else text[: width - 3] + "..."


def cut(text: str, width: int = 120) -> str:
    """``text`` at most ``width`` characters, its end elided (a list of names from a file)."""
    return text if len(text) <= width else text[: width - 3] + "..."


def shorten(message: str, limit: int = MAX_MESSAGE_CHARS) -> str:
    """``message`` at most ``limit`` characters: its head (the file and field) and its tail
    (the limit broken) kept, the middle elided."""
    if len(message) <= limit:
        return message
    head = limit * 2 // 3
    return f"{message[:head]} ... {message[-(limit - head - 5) :]}"


@dataclass(frozen=True)
class Limit:
    """One named bound on a value a file gives: a value above :attr:`value` (or not a number)
    is refused by :meth:`check` with one line naming the file, the field and this limit."""

    name: str
    """The constant's name, quoted in messages (``MAX_NETWORK_WIDTH``)."""
    value: int | float
    """The largest value accepted, in :attr:`unit`."""
    unit: str
    """What the value counts, for messages (``units``, ``s``, ``m/s``)."""

    def ok(self, value, low: int | float = 0) -> bool:
        """Whether ``value`` is a number (not a bool) in [``low``, :attr:`value`]; integers of
        any size compare exactly (no float overflow), NaN is not ok."""
        return isinstance(value, int | float) and not isinstance(value, bool) and low <= value <= self.value

    def span(self, low: int | float = 0) -> str:
        """The accepted range as messages give it: ``in [1, 8192] units (MAX_NETWORK_WIDTH)``."""
        return f"in [{low}, {self.value}] {self.unit} ({self.name})"

    def check(self, value, where: str, field: str, error: type[RaconError] = RaconError, *, low: int | float = 0):
        """``value`` when :meth:`ok`; otherwise raise ``error`` naming ``where`` (the file),
        ``field`` and this limit."""
        if not self.ok(value, low):
            raise error(f"{where}: {field} must be {self.span(low)}, got {brief_value(value)}")
        return value


MAX_NETWORK_WIDTH = Limit("MAX_NETWORK_WIDTH", 8192, "units")
"""Widest hidden layer of a policy, critic or discriminator (the paper's widest is 1024): an
8192-square float32 layer is 256 MiB, 1 GiB with its gradient and Adam moments."""
MAX_NETWORK_DEPTH = Limit("MAX_NETWORK_DEPTH", 16, "layers")
"""Most hidden layers of a network (the paper's have 2)."""
MAX_NETWORK_WEIGHTS = Limit("MAX_NETWORK_WEIGHTS", 8192 * 8192, "weights")
"""Most weights between a network's hidden layers (one 8192-square layer, 256 MiB in float32;
the paper's [1024, 512] has 0.5 M): width and depth each within their limits can still ask for
sixteen such layers."""
MAX_OBS_DIM = Limit("MAX_OBS_DIM", 8192, "values")
"""Largest observation vector of a policy (ours: a few hundred values)."""
MAX_ACTION_DIM = Limit("MAX_ACTION_DIM", 1024, "values")
"""Largest action vector of a policy (ours: 28 PD targets, 21 retrieval weights)."""
MAX_STEPS_PER_ITERATION = Limit("MAX_STEPS_PER_ITERATION", 14 * 256, "control steps")
"""Longest rollout per environment per iteration (the default is 56; 3,584 steps is two
minutes of control at 30 Hz, and the rollout storage grows with it times the environments)."""
MAX_EPISODE_S = Limit("MAX_EPISODE_S", 3600.0, "s")
"""Longest episode [s]: one hour of control at 30 Hz (108,000 steps; the default is 20 s)."""
MAX_SCRIPT_S = Limit("MAX_SCRIPT_S", 3600.0, "s")
"""Longest play script, and latest time of an entry [s]: a script is sampled into arrays of one
row per control step, and played step by step, so an hour (108,000 steps) bounds both."""
MAX_DIRECTION_DEG = Limit("MAX_DIRECTION_DEG", 3600.0, "deg")
"""Largest magnitude of a play script's commanded direction [deg] (ten turns: a direction is an
angle; beyond this a float loses the fractions of a degree)."""
MAX_ITERATION = Limit("MAX_ITERATION", 10**9, "iterations")
"""Largest training iteration a checkpoint may hold: far beyond any run (ours take thousands),
and far inside the int64 counters it is added to and logged as."""


def check_network(hidden_dims, field: str) -> None:
    """:class:`~racon_warp.errors.RaconError` naming ``field`` unless ``hidden_dims`` is 1 to :data:`MAX_NETWORK_DEPTH`
    widths, each in [1, :data:`MAX_NETWORK_WIDTH`], joined by at most
    :data:`MAX_NETWORK_WEIGHTS` weights: checked before any layer is made."""
    if not isinstance(hidden_dims, tuple | list) or not MAX_NETWORK_DEPTH.ok(len(hidden_dims), 1):
        raise RaconError(
            f"{field} must be one or more sizes, at most {MAX_NETWORK_DEPTH.value} (MAX_NETWORK_DEPTH), got {brief_value(hidden_dims)}"
        )
    for i, d in enumerate(hidden_dims):
        if not MAX_NETWORK_WIDTH.ok(d, 1) or not isinstance(d, int):
            raise RaconError(f"{field}[{i}] must be a size {MAX_NETWORK_WIDTH.span(1)}, got {brief_value(d)}")
    weights = sum(a * b for a, b in zip(hidden_dims, hidden_dims[1:]))
    if not MAX_NETWORK_WEIGHTS.ok(weights):
        raise RaconError(
            f"{field} {brief_value(list(hidden_dims))} joins its layers by {weights} weights, more than {MAX_NETWORK_WEIGHTS.value} ({MAX_NETWORK_WEIGHTS.name})"
        )


def available_memory() -> int:
    """Memory this process may still take [bytes]: the kernel's ``MemAvailable`` (or the
    physical memory, where ``/proc`` is absent), lowered to the address-space limit
    (``ulimit -v``) when one is set."""
    avail = None
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    avail = int(line.split()[1]) * 1024
                    break
    except (OSError, ValueError):
        pass
    if avail is None:
        try:
            avail = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
        except (ValueError, OSError, AttributeError):
            avail = 1 << 40  # no way to know: the format limits still bound every allocation
    try:
        import resource

        soft, _ = resource.getrlimit(resource.RLIMIT_AS)
        if soft != resource.RLIM_INFINITY:
            avail = min(avail, soft)
    except (ImportError, ValueError, OSError):
        pass
    return avail


MEMORY_SHARE = 0.5
"""Share of :func:`available_memory` one value of a file may ask for: the rest is for what is
built from it (copies, features, the simulator)."""


def check_memory(nbytes: int | float, where: str, what: str, error: type[RaconError] = RaconError) -> None:
    """Raise ``error`` naming ``where`` unless ``nbytes`` (what ``what`` would take) fits in
    :data:`MEMORY_SHARE` of the memory this machine has now: checked before the allocation."""
    have = int(MEMORY_SHARE * available_memory())
    if not (math.isfinite(nbytes) and nbytes <= have):
        need = format_bytes(nbytes) if math.isfinite(nbytes) and nbytes < 2**80 else "more memory than any machine has"
        raise error(
            f"{where}: {what} would take {need}, more than the {format_bytes(have)} this machine can give it (MEMORY_SHARE of the available memory)"
        )


def format_bytes(n: float) -> str:
    """``n`` bytes as messages give them: ``4.2 GiB``, ``17 MiB``."""
    return f"{n / 2**30:.1f} GiB" if n >= 2**30 else f"{n / 2**20:.0f} MiB"


class reading:
    """``with reading(path):`` marks ``path`` as the file being read: a :class:`MemoryError`
    leaving the block carries it (:func:`file_being_read`), so that ``racon`` reports the
    innermost file whose reading ran out of memory."""

    def __init__(self, path) -> None:
        self.path = str(path)

    def __enter__(self):
        return self

    def __exit__(self, kind, error, tb) -> bool:
        if kind is MemoryError and not getattr(error, "racon_file", None):
            try:
                error.racon_file = self.path  # the innermost file, kept as the stack unwinds
            except MemoryError:  # nothing left even for that: the error stays, unnamed
                pass
        return False


def file_being_read(error: BaseException) -> str | None:
    """The file whose reading raised ``error`` (a :class:`MemoryError` escaping :class:`reading`)."""
    return getattr(error, "racon_file", None)


__all__ = [
    "MAX_ACTION_DIM", "MAX_DIRECTION_DEG", "MAX_EPISODE_S", "MAX_ITERATION", "MAX_MESSAGE_CHARS", "MAX_NETWORK_DEPTH", "MAX_NETWORK_WEIGHTS",
    "MAX_NETWORK_WIDTH", "MAX_OBS_DIM", "MAX_SCRIPT_S", "MAX_STEPS_PER_ITERATION", "MEMORY_SHARE", "Limit", "available_memory", "brief_value",
    "check_memory", "check_network", "cut", "file_being_read", "format_bytes", "reading", "shorten",
]  # fmt: skip
