"""A display-only Newton model of characters and their ghosts, shared by the video renderer, the
interactive viewer and the browser page.

World 2k holds character k, world 2k + 1 its ghost (the retrieved reference), the ground plane is
global; one character (the default) is worlds 0 and 1. Nothing is simulated here: each frame the
recorded body transforms are written into :attr:`DisplayScene.state` and the shape colours say
which database each character uses.
"""

from __future__ import annotations

import numpy as np

from .style import GHOST_OPACITY, database_color, ghost_color

GROUND_RGB = (0.62, 0.62, 0.60)


class DisplayScene:
    def __init__(self, device: str = "cpu", asset=None, num_characters: int = 1):
        import newton
        import warp as wp

        from ..character.skeleton import ASSET_PATH

        self.device = wp.get_device(device)
        character = newton.ModelBuilder()
        character.add_mjcf(str(asset or ASSET_PATH), floating=True, enable_self_collisions=False)
        self.num_bodies = character.body_count
        """Bodies per character (15)."""
        self.shapes_per_world = character.shape_count
        """Shapes per character; character k's are [2k s, (2k + 1) s), its ghost's the next s."""
        if num_characters < 1:
            raise ValueError(f"DisplayScene.num_characters must be >= 1, got {num_characters}")
        self.num_characters = num_characters
        scene = newton.ModelBuilder()
        scene.replicate(character, 2 * num_characters)
        self.ground_shape = scene.add_ground_plane()
        """Shape index of the ground plane."""
        self.model = scene.finalize(device=self.device)
        self.state = self.model.state()
        newton.eval_fk(self.model, self.model.joint_q, self.model.joint_qd, self.state)
        self._colors = self.model.shape_color.numpy()
        self._colors[self.ground_shape] = GROUND_RGB
        if self.model.shape_opacity is not None:
            opacity = self.model.shape_opacity.numpy()
            opacity[self.is_ghost_shape(np.arange(len(opacity)))] = GHOST_OPACITY
            self.model.shape_opacity.assign(opacity)
        self._body_q = np.zeros((num_characters, 2, self.num_bodies, 7), np.float32)
        """Per character, its bodies' then its ghost's poses: the worlds' body order."""
        self._databases: list[str | None] = [None] * num_characters

    def set_pose(self, body_pos, body_rot, ref_body_pos, ref_body_rot) -> None:
        """Place the characters and their ghosts: body_pos / ref_body_pos (num_characters,
        num_bodies, 3) [m] and body_rot / ref_body_rot (num_characters, num_bodies, 4) xyzw, world
        frame; for one character the leading dimension may be left out."""
        shape = (self.num_characters, self.num_bodies)
        q = self._body_q
        q[:, 0, :, :3], q[:, 0, :, 3:] = np.reshape(body_pos, (*shape, 3)), np.reshape(body_rot, (*shape, 4))
        q[:, 1, :, :3], q[:, 1, :, 3:] = np.reshape(ref_body_pos, (*shape, 3)), np.reshape(ref_body_rot, (*shape, 4))
        self.state.body_q.assign(q.reshape(-1, 7))

    def set_database(self, name: str, character: int | None = None) -> None:
        """Colour a character (None: every one) and, lighter, its ghost by database ``name``."""
        ns, changed = self.shapes_per_world, False
        for k in range(self.num_characters) if character is None else (character,):
            if self._databases[k] != name:
                self._colors[2 * k * ns : (2 * k + 1) * ns] = database_color(name)
                self._colors[(2 * k + 1) * ns : (2 * k + 2) * ns] = ghost_color(name)
                self._databases[k], changed = name, True
        if changed:
            self.model.shape_color.assign(self._colors)

    def is_ghost_shape(self, shape_index: np.ndarray) -> np.ndarray:
        """Whether each shape index belongs to a ghost, bool, same shape as the input."""
        world = np.asarray(shape_index) // self.shapes_per_world
        return (world >= 0) & (world % 2 == 1) & (world < 2 * self.num_characters)  # no shape (-1) is no ghost
