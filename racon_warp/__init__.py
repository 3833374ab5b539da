"""racon_warp: retrieval-augmented simulated character locomotion control on Newton and Warp.

Conventions, stated once for the whole project:

- World frame: z up, metres, seconds, radians. Characters face +x at zero yaw.
- Quaternions are **xyzw** (Warp's order) everywhere inside the project. Loaders convert from
  the wxyz order of DeepMimic and MuJoCo files at the boundary.
- Body and DoF order is the skeleton order of :mod:`racon_warp.character` (15 bodies, 28 DoF),
  which is also the order of the AMP/IsaacGymEnvs motion files and of Newton's articulation.
"""

__version__ = "0.1.0"
