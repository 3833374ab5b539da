"""A display-only Newton model of one character and its ghost, shared by the video renderer and
the interactive viewer.

World 0 holds the character, world 1 the ghost (the retrieved reference), the ground plane is
global. Nothing is simulated here: each frame the recorded body transforms are written into
:attr:`DisplayScene.state` and the shape colours say which database the character uses.
"""

from __future__ import annotations

import numpy as np

from .style import GHOST_OPACITY, database_color, ghost_color

GROUND_RGB = (0.62, 0.62, 0.60)


class DisplayScene:
    def __init__(self, device: str = "cpu", asset=None):
        import newton
        import warp as wp

        from ..character.skeleton import ASSET_PATH

        self.device = wp.get_device(device)
        character = newton.ModelBuilder()
        character.add_mjcf(str(asset or ASSET_PATH), floating=True, enable_self_collisions=False)
        self.num_bodies = character.body_count
        """Bodies per character (15)."""
        self.shapes_per_world = character.shape_count
        """Shapes per character; the character's are [0, s), the ghost's [s, 2 s)."""
        scene = newton.ModelBuilder()
        scene.replicate(character, 2)
        self.ground_shape = scene.add_ground_plane()
        """Shape index of the ground plane."""
        self.model = scene.finalize(device=self.device)
        self.state = self.model.state()
        newton.eval_fk(self.model, self.model.joint_q, self.model.joint_qd, self.state)
        self._colors = self.model.shape_color.numpy()
        self._colors[self.ground_shape] = GROUND_RGB
        if self.model.shape_opacity is not None:
            opacity = self.model.shape_opacity.numpy()
            opacity[self.shapes_per_world : 2 * self.shapes_per_world] = GHOST_OPACITY
            self.model.shape_opacity.assign(opacity)
        self._body_q = np.zeros((2 * self.num_bodies, 7), np.float32)
        self._database = None

    def set_pose(self, body_pos, body_rot, ref_body_pos, ref_body_rot) -> None:
        """Place the character and the ghost: body_pos / ref_body_pos (num_bodies, 3) [m] and
        body_rot / ref_body_rot (num_bodies, 4) xyzw, world frame."""
        nb, q = self.num_bodies, self._body_q
        q[:nb, :3], q[:nb, 3:], q[nb:, :3], q[nb:, 3:] = body_pos, body_rot, ref_body_pos, ref_body_rot
        self.state.body_q.assign(q)

    def set_database(self, name: str) -> None:
        """Colour the character (and, lighter, its ghost) by database."""
        if name == self._database:
            return
        ns = self.shapes_per_world
        self._colors[:ns] = database_color(name)
        self._colors[ns : 2 * ns] = ghost_color(name)
        self.model.shape_color.assign(self._colors)
        self._database = name

    def is_ghost_shape(self, shape_index: np.ndarray) -> np.ndarray:
        """Whether each shape index belongs to the ghost, bool, same shape as the input."""
        ns = self.shapes_per_world
        return (shape_index >= ns) & (shape_index < 2 * ns)
