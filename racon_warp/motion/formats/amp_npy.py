"""AMP / poselib ``.npy`` motions (IsaacGymEnvs ``assets/amp/motions``).

``np.save`` of a dict: ``rotation['arr']`` (T, 15, 4) xyzw, local to the parent if ``is_local``
else global; ``root_translation['arr']`` (T, 3) [m]; ``skeleton_tree`` with ``node_names``,
``parent_indices`` and ``local_translation``; ``fps``. z up, and the skeleton is ours in our
body order, which is checked (names and bone offsets to 1 cm).

The dict is a pickle, and a pickle can run any code it names or hand numpy any state it likes.
These files are never unpickled: :class:`_PickleReader` (on the opcode walker that checkpoints
use too, :class:`~racon_warp.fileio.pickle_data.PickleReader`) builds the values itself, admitting only
what poselib writes (dicts, lists, tuples, strings, numbers, and numeric arrays made here from
their raw bytes), within the budgets :data:`MAX_PICKLE_DEPTH`,
:data:`MAX_PICKLE_ITEMS` and :data:`MAX_PICKLE_ARRAY_BYTES`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ... import quat
from ...character import load_skeleton
from ...character.kinematics import local_rotations_to_dofs
from ...fileio.files import declared_bytes, read_npy
from ...fileio.pickle_data import Name, PickleReader, Pseudo, brief, flag, same
from ..motion import Motion, MotionError, check_frame_count, check_motion, check_unit_quaternions

MAX_PICKLE_DEPTH = 32
"""Deepest nesting of lists, dicts and tuples accepted in an AMP pickle (poselib writes 4: the
motion dict, the skeleton tree, a field's ``{'arr': ...}``, an array's state tuple)."""
MAX_PICKLE_ITEMS = 1_000_000
"""Most values an AMP pickle may build: each opcode counts one, a value referenced again counts
its size again (one per item of a tuple, per 8 characters of a string). poselib writes ~300."""
MAX_PICKLE_ARRAY_BYTES = 1 << 30
"""Most array data an AMP pickle may hold in all [bytes] (1 GiB: poselib stores ~600 bytes per
frame, so about 8 h of motion at 60 fps)."""

_DTYPES = {"f4": np.float32, "f8": np.float64, "i4": np.int32, "i8": np.int64, "b1": np.bool_, "O8": np.object_}
"""Dtypes an AMP array may have, by the name numpy pickles (``O8`` only for the outer container)."""
_ADMITTED = {
    ("collections", "OrderedDict"): "OrderedDict",
    ("numpy", "ndarray"): "ndarray",
    ("numpy", "dtype"): "dtype",
}
# Pickle protocol 2 has no bytes opcode: it writes bytes as _codecs.encode(text, 'latin1'), and
# b'' as bytes(); both are interpreted here (text to bytes), never called.
_ADMITTED |= {("_codecs", "encode"): "encode", ("builtins", "bytes"): "bytes", ("__builtin__", "bytes"): "bytes"}
for _core in ("numpy.core", "numpy._core"):  # numpy 1 and 2 names
    _ADMITTED |= {
        (f"{_core}.multiarray", "_reconstruct"): "reconstruct",
        (f"{_core}.multiarray", "scalar"): "scalar",
        (f"{_core}.numeric", "_frombuffer"): "frombuffer",
    }


class _Dtype(Pseudo):
    """``numpy.dtype(name)``; ``dtype`` is set by the one BUILD that gives its byte order."""

    def __init__(self, name: str):
        self.name, self.dtype, self.what = name, None, "numpy dtype"


class _Array(Pseudo):
    """``_reconstruct(ndarray, (0,), b'b')``: an array waiting for the BUILD that gives its shape,
    dtype and bytes (the BUILD replaces it on the stack by the array the reader makes)."""

    what = "numpy array without its data"


class _ObjectArray(Pseudo):
    """The object array of shape () that ``np.save`` wraps a dict in: admitted only as the result."""

    what = "numpy object array"

    def __init__(self, item):
        self.item = item


class _PickleReader(PickleReader):
    """The poselib dict of an AMP file, by :class:`~racon_warp.fileio.pickle_data.PickleReader`.

    Admitted besides plain data: ``OrderedDict`` (which becomes ``dict``), and numpy arrays and
    scalars as numpy pickles them, made here with :func:`numpy.frombuffer` from their raw bytes
    with a dtype of :data:`_DTYPES`. An array may appear once (poselib shares none); refused too:
    a dtype state other than the one numpy writes for these dtypes, and anything beyond
    :data:`MAX_PICKLE_DEPTH`, :data:`MAX_PICKLE_ITEMS` or :data:`MAX_PICKLE_ARRAY_BYTES`. None of
    the pseudo-objects is a live numpy object, so nothing the file says reaches numpy's own
    reconstruction.
    """

    admitted = _ADMITTED
    unshared = (np.ndarray, _Array, _ObjectArray)

    def __init__(self, path: Path):
        super().__init__(
            max_depth=(MAX_PICKLE_DEPTH, "MAX_PICKLE_DEPTH"), max_items=(MAX_PICKLE_ITEMS, "MAX_PICKLE_ITEMS")
        )
        self.path = path
        self.array_bytes = 0

    def refuse(self, what: str) -> MotionError:
        return MotionError(f"{self.path}: AMP motion file refused: {what}")

    def garbled(self, what: str) -> MotionError:
        return MotionError(f"{self.path}: not a readable AMP motion file (garbled or truncated pickle: {what})")

    def describe(self, value) -> str:
        return "array" if isinstance(value, self.unshared) else super().describe(value)

    def finish(self, result):
        return result.item if isinstance(result, _ObjectArray) else result

    # -- numpy, interpreted -------------------------------------------------------------------
    def call(self, func, args):
        """REDUCE: ``func(*args)`` for the admitted names, interpreted here."""
        if func.name == "OrderedDict" and same(args, ()):
            return self.new({})
        if func.name == "encode" and len(args) == 2 and isinstance(args[0], str) and same(args[1], "latin1"):
            if self.array_bytes + len(args[0]) > MAX_PICKLE_ARRAY_BYTES:
                raise self.refuse(
                    f"holds more than the {MAX_PICKLE_ARRAY_BYTES} bytes of arrays accepted (MAX_PICKLE_ARRAY_BYTES)"
                )
            try:
                return args[0].encode("latin1")
            except UnicodeEncodeError:
                raise self.refuse("protocol-2 bytes holding characters beyond latin-1") from None
        if func.name == "bytes" and same(args, ()):
            return b""
        if (
            func.name == "reconstruct"
            and len(args) == 3
            and isinstance(args[0], Name)
            and args[0].name == "ndarray"
            and same(args[1:], ((0,), b"b"))
        ):
            return _Array()
        if (
            func.name == "dtype"
            and len(args) == 3
            and isinstance(args[0], str)
            and args[0] in _DTYPES
            and flag(args[1])
            and flag(args[2])
        ):
            return _Dtype(args[0])
        if func.name == "scalar" and len(args) == 2 and isinstance(args[1], bytes):
            return self.array(args[1], args[0], ())[()]
        if (
            func.name == "frombuffer"
            and len(args) == 4
            and isinstance(args[0], bytes)
            and isinstance(args[3], str)
            and args[3] in ("C", "F")
        ):
            return self.array(args[0], args[1], args[2], fortran=args[3] == "F")
        raise self.refuse(f"numpy {func.name} called with {brief(args)}")

    def build(self, obj, state):
        """BUILD: the state numpy writes for a dtype (its byte order) or an array (its shape,
        dtype and bytes), checked and applied here; BUILD on anything else is refused."""
        if isinstance(obj, _Dtype) and obj.dtype is None:
            base = np.dtype(_DTYPES[obj.name])
            orders = ("|",) if base.itemsize == 1 or base.hasobject else ("<", ">", "=")
            if not (
                isinstance(state, tuple)
                and len(state) == 8
                and isinstance(state[1], str)
                and state[1] in orders
                and same(state[:1] + state[2:], (3, None, None, None, -1, -1, base.flags))
            ):
                raise self.refuse(f"numpy dtype {obj.name} with state {brief(state)}")
            obj.dtype = base.newbyteorder(state[1])
            return obj
        if isinstance(obj, _Array):
            if not (isinstance(state, tuple) and len(state) == 5 and same(state[0], 1) and flag(state[3])):
                raise self.refuse(f"numpy array state {brief(state)}")
            _, shape, dtype, fortran, raw = state
            if isinstance(dtype, _Dtype) and dtype.name == "O8":
                if not same(shape, ()) or not isinstance(raw, list) or len(raw) != 1:
                    raise self.refuse(
                        f"numpy object array of shape {brief(shape)} (only the outer container holds objects)"
                    )
                return _ObjectArray(raw[0])
            if not isinstance(raw, bytes):
                raise self.refuse(f"numpy array data of type {type(raw).__name__}")
            return self.array(raw, dtype, shape, fortran=bool(fortran))
        what = obj.what if isinstance(obj, Pseudo) else type(obj).__name__
        raise self.refuse(f"BUILD of a {'numpy dtype whose state is already set' if isinstance(obj, _Dtype) else what}")

    def array(self, raw: bytes, dtype, shape, *, fortran: bool = False) -> np.ndarray:
        """A new array of ``shape`` from ``raw``, whose size must be the shape's."""
        if not isinstance(dtype, _Dtype) or dtype.dtype is None or dtype.name == "O8":
            raise self.refuse(
                f"numpy data with a dtype of type {getattr(dtype, 'name', type(dtype).__name__)!r:.50} (one of {', '.join(list(_DTYPES)[:-1])} is read)"
            )
        if not (isinstance(shape, tuple) and len(shape) <= 32 and all(type(n) is int and n >= 0 for n in shape)):
            raise self.refuse(f"numpy array of shape {brief(shape)}")
        need = declared_bytes(shape, dtype.dtype)
        if need != len(raw):
            raise MotionError(
                f"{self.path}: pickled numpy array of shape {shape} does not match its {len(raw)} data bytes"
            )
        self.array_bytes += need
        if self.array_bytes > MAX_PICKLE_ARRAY_BYTES:
            raise self.refuse(
                f"holds more than the {MAX_PICKLE_ARRAY_BYTES} bytes of arrays accepted (MAX_PICKLE_ARRAY_BYTES)"
            )
        if dtype.dtype.kind == "b" and raw and max(raw) > 1:
            raise self.refuse("a numpy bool array holding bytes other than 0 and 1")
        return np.frombuffer(bytearray(raw), dtype=dtype.dtype).reshape(shape, order="F" if fortran else "C")


def _read_pickled_dict(path: Path) -> dict:
    """The dict inside an AMP ``.npy`` (an object array of shape ()), read by :class:`_PickleReader`."""
    size = path.stat().st_size  # bounded by load_motion
    with open(path, "rb") as f:
        result = read_npy(f, size, str(path), allow_object=True)
        if not isinstance(result, tuple):
            raise MotionError(
                f"{path}: expected a pickled dict (poselib SkeletonMotion), got an array of shape {result.shape}"
            )
        (shape, _, _), _ = result
        if shape != ():
            raise MotionError(
                f"{path}: expected a pickled dict (poselib SkeletonMotion), got an object array of shape {shape}"
            )
        body = f.read()
    data = _PickleReader(path).read(body)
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
    if shape[0] is None and isinstance(value, np.ndarray | list) and len(value) > 0:
        check_frame_count(len(value), str(path))  # before the float64 copy
    try:
        with np.errstate(invalid="ignore"):  # a signalling NaN in float32 data warns; NaN is refused below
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
    if (
        not isinstance(names, list | tuple)
        or not all(isinstance(n, str) for n in names)
        or tuple(names) != skel.body_names
    ):
        raise MotionError(f"{path}: wrong skeleton: bodies {brief(names)} differ from ours {skel.body_names}")
    offsets = _arr(tree, "local_translation", path, (skel.num_bodies, 3))
    err = np.abs(offsets[1:] - skel.offsets[1:]).max()
    if not err <= 0.01:
        raise MotionError(f"{path}: wrong skeleton: bone offsets differ from ours by {err:.3f} m")
    rot = _arr(data, "rotation", path, (None, skel.num_bodies, 4))
    pos = _arr(data, "root_translation", path, (None, 3))
    t = len(rot)
    if t == 0 or len(pos) != t:
        raise MotionError(
            f"{path}: field rotation has {t} frames and root_translation {len(pos)}; need the same number, at least 1"
        )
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
