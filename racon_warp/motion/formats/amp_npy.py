"""AMP / poselib ``.npy`` motions (IsaacGymEnvs ``assets/amp/motions``).

``np.save`` of a dict: ``rotation['arr']`` (T, 15, 4) xyzw, local to the parent if ``is_local``
else global; ``root_translation['arr']`` (T, 3) [m]; ``skeleton_tree`` with ``node_names``,
``parent_indices`` and ``local_translation``; ``fps``. z up, and the skeleton is ours in our
body order, which is checked (names and bone offsets to 1 cm).

The dict is a pickle, and a pickle can run any code it names. These files are read by
:class:`_MotionUnpickler`, which admits only what poselib writes: dicts (``OrderedDict``),
lists, tuples, strings, numbers and numeric numpy arrays, scalars and dtypes. Any other class or
function named in the file is refused before it is looked up, so nothing in the file runs.
"""

from __future__ import annotations

import collections
import io
import pickle
from pathlib import Path

import numpy as np

from ... import quat
from ...character import load_skeleton
from ...character.kinematics import local_rotations_to_dofs
from ...io import declared_bytes, read_npy
from ..motion import Motion, MotionError, check_motion, check_unit_quaternions

_PLAIN_KINDS = "biufcSU"
"""numpy dtype kinds admitted in a pickle: bool, integers, floats, complex, bytes, str."""


def _plain_dtype(dtype, path: Path, *, allow_object: bool = False) -> np.dtype:
    """``dtype`` if numeric or string (or plain ``object`` where allowed), else refuse."""
    if isinstance(dtype, np.dtype) and allow_object and dtype == np.dtype(object):
        return dtype
    if not isinstance(dtype, np.dtype) or dtype.kind not in _PLAIN_KINDS or dtype.names is not None or dtype.subdtype is not None or dtype.itemsize == 0:
        raise MotionError(f"{path}: refused: pickled numpy array of dtype {dtype!r} (only plain numeric and string arrays are read)")
    return dtype


class _PickledArray(np.ndarray):
    """An empty array from ``_reconstruct`` whose ``__setstate__`` checks the state first: a
    plain dtype and exactly as many data bytes (or, for ``object`` arrays such as the file's
    outer container, list items, themselves unpickled under the same rules) as the shape says."""

    _path = Path()

    def __setstate__(self, state):
        if not (isinstance(state, tuple) and len(state) == 5):
            raise MotionError(f"{self._path}: refused: malformed pickled numpy array")
        _, shape, dtype, _, raw = state
        dtype = _plain_dtype(dtype, self._path, allow_object=True)
        if not isinstance(shape, tuple) or len(shape) > 32 or not all(isinstance(n, int) and n >= 0 for n in shape):
            raise MotionError(f"{self._path}: refused: pickled numpy array of shape {shape!r:.100}")
        if dtype.hasobject:
            ok, have = isinstance(raw, list) and len(raw) == int(np.prod(shape, dtype=object)), f"{len(raw) if isinstance(raw, list) else 0} items"
        else:
            ok, have = isinstance(raw, bytes | bytearray) and declared_bytes(shape, dtype) == len(raw), f"{len(raw) if isinstance(raw, bytes | bytearray) else 0} data bytes"
        if not ok:
            raise MotionError(f"{self._path}: pickled numpy array of shape {shape} does not match its {have}")
        super().__setstate__(state)


class _NdarrayName:
    """Stands for ``numpy.ndarray`` inside a pickle: usable as ``_reconstruct``'s subtype only."""


class _MotionUnpickler(pickle.Unpickler):
    def __init__(self, file, path: Path):
        super().__init__(file)
        self.path = path
        array_type = type("_PickledArray", (_PickledArray,), {"_path": path})

        def reconstruct(subtype, shape, typecode):
            if subtype is not _NdarrayName or shape != (0,):
                raise MotionError(f"{path}: refused: pickled numpy array reconstruction of {subtype!r}")
            return array_type((0,), dtype=np.uint8)

        def dtype(spec, align=False, copy=False):
            if not isinstance(spec, str) or len(spec) > 8:
                raise MotionError(f"{path}: refused: pickled numpy dtype {spec!r}")
            try:
                return _plain_dtype(np.dtype(spec), path, allow_object=True)
            except TypeError:
                raise MotionError(f"{path}: refused: pickled numpy dtype {spec!r}") from None

        def scalar(dtype, raw=None):
            _plain_dtype(dtype, path)
            if not isinstance(raw, bytes) or len(raw) != dtype.itemsize:
                raise MotionError(f"{path}: malformed pickled numpy scalar of dtype {dtype}")
            return np.frombuffer(raw, dtype=dtype)[0]

        def frombuffer(buffer, dtype, shape, order):
            _plain_dtype(dtype, path)
            if not isinstance(buffer, bytes | bytearray) or not isinstance(shape, tuple) or order not in ("C", "F"):
                raise MotionError(f"{path}: malformed pickled numpy array")
            if not all(isinstance(n, int) and n >= 0 for n in shape) or declared_bytes(shape, dtype) != len(buffer):
                raise MotionError(f"{path}: pickled numpy array of shape {shape} does not match its {len(buffer)} data bytes")
            return np.frombuffer(bytearray(buffer), dtype=dtype).reshape(shape, order=order)

        self.admitted = {
            ("collections", "OrderedDict"): collections.OrderedDict,
            ("numpy", "ndarray"): _NdarrayName,
            ("numpy", "dtype"): dtype,
        }
        for core in ("numpy.core", "numpy._core"):
            self.admitted[(f"{core}.multiarray", "_reconstruct")] = reconstruct
            self.admitted[(f"{core}.multiarray", "scalar")] = scalar
            self.admitted[(f"{core}.numeric", "_frombuffer")] = frombuffer

    def find_class(self, module, name):
        found = self.admitted.get((module, name))
        if found is None:
            raise MotionError(f"{self.path}: AMP motion file refused: pickled object of type {module}.{name}")
        return found

    def persistent_load(self, pid):
        raise MotionError(f"{self.path}: AMP motion file refused: pickled persistent reference")


def _read_pickled_dict(path: Path) -> dict:
    """The dict inside an AMP ``.npy`` (an object array of shape ()), through the restricted unpickler."""
    size = path.stat().st_size  # bounded by load_motion
    with open(path, "rb") as f:
        result = read_npy(f, size, str(path), allow_object=True)
        if not isinstance(result, tuple):
            raise MotionError(f"{path}: expected a pickled dict (poselib SkeletonMotion), got an array of shape {result.shape}")
        (shape, _, _), _ = result
        if shape != ():
            raise MotionError(f"{path}: expected a pickled dict (poselib SkeletonMotion), got an object array of shape {shape}")
        body = f.read()
    try:
        outer = _MotionUnpickler(io.BytesIO(body), path).load()
        data = outer.item() if isinstance(outer, np.ndarray) and outer.dtype.hasobject and outer.shape == () else outer
    except MotionError:
        raise
    except (pickle.UnpicklingError, EOFError, ValueError, TypeError, AttributeError, IndexError, KeyError, OverflowError, MemoryError, RecursionError) as e:
        # what a garbled or truncated pickle raises from the (restricted) unpickler
        raise MotionError(f"{path}: not a readable AMP motion file (garbled or truncated pickle: {type(e).__name__}: {e})") from None
    if not isinstance(data, dict):
        raise MotionError(f"{path}: expected a pickled dict (poselib SkeletonMotion), got {type(data).__name__}")
    return data


def _arr(data: dict, key: str, path: Path, shape: tuple) -> np.ndarray:
    """Field ``key`` (poselib's ``{'arr': ...}`` or a bare array) as float64 of ``shape`` (``None``: any T)."""
    value = data.get(key)
    if isinstance(value, dict):
        value = value.get("arr")
    if value is None:
        raise MotionError(f"{path}: field {key!r} is missing")
    try:
        out = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):
        raise MotionError(f"{path}: field {key!r} is not a numeric array") from None
    t = out.shape[0] if out.ndim == len(shape) and out.ndim > 0 else -1
    want = tuple(t if n is None else n for n in shape)
    if out.shape != want or t < 0:
        pretty = tuple("T" if n is None else n for n in shape)
        raise MotionError(f"{path}: field {key!r} must have shape {pretty}, got {out.shape}")
    return out


def _number(value, path: Path, key: str) -> float:
    if isinstance(value, np.ndarray) and value.shape == ():
        value = value[()]
    if isinstance(value, bool | np.bool_) or not isinstance(value, int | float | np.integer | np.floating):
        raise MotionError(f"{path}: field {key!r} must be a number, got {type(value).__name__}")
    return float(value)


def load_amp_npy(path: str | Path, *, label: str = "") -> Motion:
    path = Path(path)
    data = _read_pickled_dict(path)
    skel = load_skeleton()
    tree = data.get("skeleton_tree")
    if not isinstance(tree, dict):
        raise MotionError(f"{path}: field 'skeleton_tree' is missing or not a dict")
    names = tree.get("node_names")
    if not isinstance(names, list | tuple) or not all(isinstance(n, str) for n in names) or tuple(names) != skel.body_names:
        raise MotionError(f"{path}: wrong skeleton: bodies {names!r:.300} differ from ours {skel.body_names}")
    offsets = _arr(tree, "local_translation", path, (skel.num_bodies, 3))
    err = np.abs(offsets[1:] - skel.offsets[1:]).max()
    if not err <= 0.01:
        raise MotionError(f"{path}: wrong skeleton: bone offsets differ from ours by {err:.3f} m")
    rot = _arr(data, "rotation", path, (None, skel.num_bodies, 4))
    pos = _arr(data, "root_translation", path, (None, 3))
    t = len(rot)
    if t == 0 or len(pos) != t:
        raise MotionError(f"{path}: field rotation has {t} frames and root_translation {len(pos)}; need the same number, at least 1")
    check_unit_quaternions(rot, str(path), "rotation")
    rot = quat.normalize(rot)
    is_local = data.get("is_local", True)
    if not isinstance(is_local, bool | np.bool_):
        raise MotionError(f"{path}: field 'is_local' must be True or False, got {type(is_local).__name__}")
    if is_local:
        local = rot
    else:
        local = rot.copy()
        for b in range(1, skel.num_bodies):
            local[:, b] = quat.mul(quat.conj(rot[:, skel.parents[b]]), rot[:, b])
    motion = Motion(
        fps=_number(data.get("fps", 0), path, "fps"),
        root_pos=pos,
        root_rot=local[:, 0],
        dofs=local_rotations_to_dofs(skel, local),
        label=label or path.stem.replace("amp_humanoid_", ""),
        source=str(path),
    )
    check_motion(motion)
    return motion
