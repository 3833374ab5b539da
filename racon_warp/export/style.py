"""Colours that say which database a character uses: the same in the viewer, USD and videos."""

from __future__ import annotations

import zlib

NAMED_COLORS: dict[str, tuple[float, float, float]] = {
    "locomotion": (0.26, 0.52, 0.86),  # blue
    "cartwheel": (0.93, 0.55, 0.15),  # orange
    "zombie": (0.35, 0.72, 0.30),  # green
}
"""Display colours (sRGB in [0, 1]) of the named databases."""

PALETTE: tuple[tuple[float, float, float], ...] = (
    (0.80, 0.30, 0.55),  # magenta
    (0.55, 0.40, 0.80),  # violet
    (0.20, 0.70, 0.70),  # teal
    (0.85, 0.75, 0.20),  # yellow
    (0.60, 0.45, 0.30),  # brown
    (0.90, 0.35, 0.30),  # red
)
"""Colours of other (plug-in) databases, chosen by a stable hash of the name."""

GHOST_OPACITY = 0.35
"""Opacity of the retrieved-reference ghost."""


def database_color(name: str) -> tuple[float, float, float]:
    """Display colour (sRGB in [0, 1]) of a database by the name it is known by (its
    :attr:`~racon_warp.motion.registry.DatabaseRef.key`: ``z.npz`` is ``z``).

    Named databases have fixed colours; any other name gets a palette colour chosen by a stable
    hash, so the same database has the same colour in every tool and run.
    """
    for key, color in NAMED_COLORS.items():
        if key in name.lower():
            return color
    return PALETTE[zlib.crc32(name.encode()) % len(PALETTE)]


def ghost_color(name: str) -> tuple[float, float, float]:
    """The ghost's colour: the database colour blended halfway to white."""
    return tuple(0.5 * (c + 1.0) for c in database_color(name))
