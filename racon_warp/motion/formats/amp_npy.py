"""AMP / poselib ``.npy`` motions (IsaacGymEnvs ``assets/amp/motions``).

``np.save`` of a dict: ``rotation['arr']`` (T, 15, 4) xyzw, local to the parent if ``is_local``
else global; ``root_translation['arr']`` (T, 3) [m]; ``skeleton_tree`` with ``node_names``,
``parent_indices`` and ``local_translation``; ``fps``. z up, and the skeleton is ours in our
body order, which is checked (names and bone offsets to 1 cm).

The dict is a pickle, and a pickle can run any code it names or hand numpy any state it likes.
These files are never unpickled: :class:`_PickleReader` walks the opcodes and builds the values
itself, admitting only what poselib writes (dicts, lists, tuples, strings, numbers, and numeric
arrays made here from their raw bytes), within the budgets :data:`MAX_PICKLE_DEPTH`,
:data:`MAX_PICKLE_ITEMS` and :data:`MAX_PICKLE_ARRAY_BYTES`.
"""

from __future__ import annotations

import io
import pickletools
from pathlib import Path

import numpy as np

from ... import quat
from ...character import load_skeleton
from ...character.kinematics import local_rotations_to_dofs
from ...io import declared_bytes, read_npy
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
_ADMITTED = {("collections", "OrderedDict"): "OrderedDict", ("numpy", "ndarray"): "ndarray", ("numpy", "dtype"): "dtype"}
for _core in ("numpy.core", "numpy._core"):  # numpy 1 and 2 names
    _ADMITTED |= {(f"{_core}.multiarray", "_reconstruct"): "reconstruct", (f"{_core}.multiarray", "scalar"): "scalar", (f"{_core}.numeric", "_frombuffer"): "frombuffer"}
_VALUE_OPS = {
    "NONE", "NEWTRUE", "NEWFALSE", "INT", "BININT", "BININT1", "BININT2", "LONG", "LONG1", "LONG4", "FLOAT", "BINFLOAT",
    "UNICODE", "SHORT_BINUNICODE", "BINUNICODE", "BINUNICODE8", "SHORT_BINBYTES", "BINBYTES", "BINBYTES8", "BYTEARRAY8",
}  # fmt: skip
"""Opcodes that push their argument: None, bools, numbers, strings and bytes."""
_CONSTANTS = {"NONE": None, "NEWTRUE": True, "NEWFALSE": False}


def _same(value, expected) -> bool:
    """``value == expected`` for plain values and tuples of them, types included, without asking
    an array or pseudo-object to compare itself."""
    if isinstance(expected, tuple):
        return isinstance(value, tuple) and len(value) == len(expected) and all(_same(v, e) for v, e in zip(value, expected, strict=True))
    return type(value) is type(expected) and value == expected


def _flag(value) -> bool:
    """A pickled bool, which numpy 1 may write as 0 or 1."""
    return type(value) in (bool, int) and value in (0, 1)


class _Pseudo:
    """What the reader holds in place of a numpy object or a class the pickle names: plain data
    the reader interprets itself. None of it is a live numpy object, so nothing the file says
    reaches numpy's own reconstruction."""

    what = "numpy object"


class _Name(_Pseudo):
    """An admitted global (``numpy.dtype``, ``_reconstruct``...): only the reader calls it."""

    def __init__(self, name: str):
        self.name, self.what = name, f"reference to {name}"


class _Dtype(_Pseudo):
    """``numpy.dtype(name)``; ``dtype`` is set by the one BUILD that gives its byte order."""

    def __init__(self, name: str):
        self.name, self.dtype, self.what = name, None, "numpy dtype"


class _Array(_Pseudo):
    """``_reconstruct(ndarray, (0,), b'b')``: an array waiting for the BUILD that gives its shape,
    dtype and bytes (the BUILD replaces it on the stack by the array the reader makes)."""

    what = "numpy array without its data"


class _ObjectArray(_Pseudo):
    """The object array of shape () that ``np.save`` wraps a dict in: admitted only as the result."""

    what = "numpy object array"

    def __init__(self, item):
        self.item = item


class _PickleReader:
    """Builds the value of a poselib pickle by walking its opcodes (tokenised by
    :func:`pickletools.genops`; the values are made here, not by :mod:`pickle`).

    Admitted: None, bools, 64-bit integers, floats, strings, bytes, lists, dicts (``OrderedDict``
    becomes ``dict``), tuples, and numpy arrays and scalars as numpy pickles them, made here with
    :func:`numpy.frombuffer` from their raw bytes with a dtype of :data:`_DTYPES`. A list, dict or
    array may appear once (poselib shares none); refused too: any other opcode or name, a dtype
    state other than the one numpy writes for these dtypes, and anything beyond
    :data:`MAX_PICKLE_DEPTH`, :data:`MAX_PICKLE_ITEMS` or :data:`MAX_PICKLE_ARRAY_BYTES`.
    """

    def __init__(self, path: Path):
        self.path = path
        self.stack: list = []
        self.marks: list[int] = []
        self.memo: dict = {}
        self.meta: dict[int, list] = {}
        """id of each list, dict and tuple, set when the reader makes it -> [nesting depth, weight
        when referenced again (None: not shareable), holds only data (no pseudo-object)]."""
        self.items = 0
        self.array_bytes = 0

    def refuse(self, what: str) -> MotionError:
        return MotionError(f"{self.path}: AMP motion file refused: {what}")

    def garbled(self, what: str) -> MotionError:
        return MotionError(f"{self.path}: not a readable AMP motion file (garbled or truncated pickle: {what})")

    def read(self, body: bytes):
        try:
            for op, arg, pos in pickletools.genops(io.BytesIO(body)):
                self.charge(1)
                name = op.name
                if name == "STOP":
                    result = self.pop()
                    if self.stack or self.marks:
                        raise self.garbled(f"{len(self.stack)} values left on the stack at byte {pos}")
                    return result.item if isinstance(result, _ObjectArray) else result
                if name in _VALUE_OPS:
                    self.stack.append(self.value(name, arg))
                elif name in ("PROTO", "FRAME"):
                    pass
                elif name in ("PUT", "BINPUT", "LONG_BINPUT", "MEMOIZE"):
                    self.memo[len(self.memo) if name == "MEMOIZE" else arg] = self.top()
                elif name in ("GET", "BINGET", "LONG_BINGET"):
                    self.stack.append(self.get(arg))
                elif name == "MARK":
                    self.marks.append(len(self.stack))
                elif name in ("EMPTY_LIST", "EMPTY_DICT", "LIST", "DICT"):
                    container = self.new([] if "LIST" in name else {})
                    content = self.pop_mark() if name in ("LIST", "DICT") else []
                    self.stack.append(container)
                    self.insert(container, content)
                elif name in ("EMPTY_TUPLE", "TUPLE", "TUPLE1", "TUPLE2", "TUPLE3"):
                    n = {"EMPTY_TUPLE": 0, "TUPLE1": 1, "TUPLE2": 2, "TUPLE3": 3}.get(name)
                    self.stack.append(self.tuple(self.pop_mark() if n is None else [self.pop() for _ in range(n)][::-1]))
                elif name in ("APPEND", "SETITEM"):
                    content = [self.pop() for _ in range(1 if name == "APPEND" else 2)][::-1]
                    self.insert(self.top(), content)
                elif name in ("APPENDS", "SETITEMS"):
                    content = self.pop_mark()
                    self.insert(self.top(), content)
                elif name == "GLOBAL":
                    module, _, attr = arg.partition(" ")
                    self.stack.append(self.name(module, attr))
                elif name == "STACK_GLOBAL":
                    attr, module = self.pop(), self.pop()
                    if not (isinstance(module, str) and isinstance(attr, str)):
                        raise self.garbled(f"STACK_GLOBAL of a {type(module).__name__} and a {type(attr).__name__}")
                    self.stack.append(self.name(module, attr))
                elif name == "REDUCE":
                    args = self.pop()
                    self.stack.append(self.call(self.pop(), args))
                elif name == "BUILD":
                    state = self.pop()
                    self.stack.append(self.build(self.pop(), state))
                elif name in ("PERSID", "BINPERSID"):
                    raise self.refuse("pickled persistent reference")
                else:
                    raise self.refuse(f"pickle opcode {name} at byte {pos} (poselib files do not use it)")
        except ValueError as e:  # what genops raises for unknown opcodes and arguments cut short; not ours
            if isinstance(e, MotionError):
                raise
            raise self.garbled(f"{type(e).__name__}: {e}") from None
        raise self.garbled("no STOP opcode")

    # -- the stack and the budgets ------------------------------------------------------------
    def charge(self, n: int) -> None:
        self.items += n
        if self.items > MAX_PICKLE_ITEMS:
            raise self.refuse(f"builds more than the {MAX_PICKLE_ITEMS} values accepted (MAX_PICKLE_ITEMS)")

    def top(self):
        if len(self.stack) <= (self.marks[-1] if self.marks else 0):
            raise self.garbled("stack underflow")
        return self.stack[-1]

    def pop(self):
        self.top()
        return self.stack.pop()

    def pop_mark(self) -> list:
        if not self.marks:
            raise self.garbled("no MARK")
        at = self.marks.pop()
        content = self.stack[at:]
        del self.stack[at:]
        return content

    def get(self, key):
        if key not in self.memo:
            raise self.garbled(f"memo entry {key} read before it is written")
        value = self.memo[key]
        weight = self.weight(value)
        if weight is None:
            what = "array" if isinstance(value, np.ndarray | _Array | _ObjectArray) else type(value).__name__
            raise self.refuse(f"a {what} referenced twice (poselib writes each list, dict and array once)")
        self.charge(weight)
        return value

    def weight(self, value) -> int | None:
        """What referencing ``value`` again costs (:data:`MAX_PICKLE_ITEMS`), or None where it
        may not be shared: a mutable container or an array, which a reader could expand."""
        if isinstance(value, list | dict | tuple):
            return self.meta[id(value)][1]
        if isinstance(value, str | bytes):
            return 1 + len(value) // 8
        if isinstance(value, np.ndarray | _Array | _ObjectArray):
            return None
        return 1

    # -- values and containers ----------------------------------------------------------------
    def value(self, name: str, arg):
        if name in _CONSTANTS:  # genops gives these no argument
            return _CONSTANTS[name]
        if isinstance(arg, int) and not isinstance(arg, bool) and not -(1 << 63) <= arg < 1 << 64:
            raise self.refuse(f"an integer of {arg.bit_length()} bits (at most 64 are read)")
        return bytes(arg) if name == "BYTEARRAY8" else arg

    def new(self, container):
        self.meta[id(container)] = [1, None, True]
        return container

    def tuple(self, content: list) -> tuple:
        metas = [self.meta[id(v)] if isinstance(v, list | dict | tuple) else None for v in content]
        depth = 1 + max((m[0] for m in metas if m), default=0)
        if depth > MAX_PICKLE_DEPTH:
            raise self.refuse(f"nests containers deeper than the {MAX_PICKLE_DEPTH} levels accepted (MAX_PICKLE_DEPTH)")
        weights = [self.weight(v) for v in content]
        weight = None if None in weights else 1 + sum(weights)
        plain = all((m[2] if m else not isinstance(v, _Pseudo)) for v, m in zip(content, metas, strict=True))
        result = tuple(content)
        self.meta[id(result)] = [depth, weight, plain]
        return result

    def insert(self, container, content: list) -> None:
        """``content`` into a list (items) or a dict (key, value pairs), data only."""
        if isinstance(container, list):
            values = content
        elif isinstance(container, dict):
            if len(content) % 2:
                raise self.garbled("a dict item without its value")
            keys, values = content[0::2], content[1::2]
            for k in keys:
                if not isinstance(k, str | int):
                    raise self.refuse(f"a dict key of type {type(k).__name__} (poselib's keys are strings)")
        else:
            raise self.garbled(f"items added to a {getattr(container, 'what', type(container).__name__)}")
        meta = self.meta[id(container)]
        for v in values:
            if isinstance(v, _Pseudo) or (isinstance(v, tuple) and not self.meta[id(v)][2]):
                raise self.refuse(f"a {getattr(v, 'what', 'tuple of numpy objects')} inside a {type(container).__name__}")
            if isinstance(v, list | dict | tuple):
                meta[0] = max(meta[0], 1 + self.meta[id(v)][0])
        if meta[0] > MAX_PICKLE_DEPTH:
            raise self.refuse(f"nests containers deeper than the {MAX_PICKLE_DEPTH} levels accepted (MAX_PICKLE_DEPTH)")
        if isinstance(container, list):
            container.extend(values)
        else:
            container.update(zip(keys, values, strict=True))

    # -- numpy, interpreted -------------------------------------------------------------------
    def name(self, module: str, attr: str) -> _Name:
        name = _ADMITTED.get((module, attr))
        if name is None:
            raise self.refuse(f"pickled object of type {module}.{attr}")
        return _Name(name)

    def call(self, func, args):
        """REDUCE: ``func(*args)`` for the admitted names, interpreted here."""
        if not isinstance(func, _Name) or not isinstance(args, tuple):
            raise self.garbled(f"REDUCE of a {type(func).__name__} with {type(args).__name__} arguments")
        if func.name == "OrderedDict" and _same(args, ()):
            return self.new({})
        if func.name == "reconstruct" and len(args) == 3 and isinstance(args[0], _Name) and args[0].name == "ndarray" and _same(args[1:], ((0,), b"b")):
            return _Array()
        if func.name == "dtype" and len(args) == 3 and isinstance(args[0], str) and args[0] in _DTYPES and _flag(args[1]) and _flag(args[2]):
            return _Dtype(args[0])
        if func.name == "scalar" and len(args) == 2 and isinstance(args[1], bytes):
            return self.array(args[1], args[0], ())[()]
        if func.name == "frombuffer" and len(args) == 4 and isinstance(args[0], bytes) and isinstance(args[3], str) and args[3] in ("C", "F"):
            return self.array(args[0], args[1], args[2], fortran=args[3] == "F")
        raise self.refuse(f"numpy {func.name} called with {args!r:.100}")

    def build(self, obj, state):
        """BUILD: the state numpy writes for a dtype (its byte order) or an array (its shape,
        dtype and bytes), checked and applied here; BUILD on anything else is refused."""
        if isinstance(obj, _Dtype) and obj.dtype is None:
            base = np.dtype(_DTYPES[obj.name])
            orders = ("|",) if base.itemsize == 1 or base.hasobject else ("<", ">", "=")
            if not (isinstance(state, tuple) and len(state) == 8 and isinstance(state[1], str) and state[1] in orders and _same(state[:1] + state[2:], (3, None, None, None, -1, -1, base.flags))):
                raise self.refuse(f"numpy dtype {obj.name} with state {state!r:.100}")
            obj.dtype = base.newbyteorder(state[1])
            return obj
        if isinstance(obj, _Array):
            if not (isinstance(state, tuple) and len(state) == 5 and _same(state[0], 1) and _flag(state[3])):
                raise self.refuse(f"numpy array state {state!r:.100}")
            _, shape, dtype, fortran, raw = state
            if isinstance(dtype, _Dtype) and dtype.name == "O8":
                if not _same(shape, ()) or not isinstance(raw, list) or len(raw) != 1:
                    raise self.refuse(f"numpy object array of shape {shape!r:.50} (only the outer container holds objects)")
                return _ObjectArray(raw[0])
            if not isinstance(raw, bytes):
                raise self.refuse(f"numpy array data of type {type(raw).__name__}")
            return self.array(raw, dtype, shape, fortran=bool(fortran))
        what = obj.what if isinstance(obj, _Pseudo) else type(obj).__name__
        raise self.refuse(f"BUILD of a {'numpy dtype whose state is already set' if isinstance(obj, _Dtype) else what}")

    def array(self, raw: bytes, dtype, shape, *, fortran: bool = False) -> np.ndarray:
        """A new array of ``shape`` from ``raw``, whose size must be the shape's."""
        if not isinstance(dtype, _Dtype) or dtype.dtype is None or dtype.name == "O8":
            raise self.refuse(f"numpy data with a dtype of type {getattr(dtype, 'name', type(dtype).__name__)!r:.50} (one of {', '.join(list(_DTYPES)[:-1])} is read)")
        if not (isinstance(shape, tuple) and len(shape) <= 32 and all(type(n) is int and n >= 0 for n in shape)):
            raise self.refuse(f"numpy array of shape {shape!r:.100}")
        need = declared_bytes(shape, dtype.dtype)
        if need != len(raw):
            raise MotionError(f"{self.path}: pickled numpy array of shape {shape} does not match its {len(raw)} data bytes")
        self.array_bytes += need
        if self.array_bytes > MAX_PICKLE_ARRAY_BYTES:
            raise self.refuse(f"holds more than the {MAX_PICKLE_ARRAY_BYTES} bytes of arrays accepted (MAX_PICKLE_ARRAY_BYTES)")
        if dtype.dtype.kind == "b" and raw and max(raw) > 1:
            raise self.refuse("a numpy bool array holding bytes other than 0 and 1")
        return np.frombuffer(bytearray(raw), dtype=dtype.dtype).reshape(shape, order="F" if fortran else "C")


def _read_pickled_dict(path: Path) -> dict:
    """The dict inside an AMP ``.npy`` (an object array of shape ()), read by :class:`_PickleReader`."""
    size = path.stat().st_size  # bounded by load_motion
    with open(path, "rb") as f:
        result = read_npy(f, size, str(path), allow_object=True)
        if not isinstance(result, tuple):
            raise MotionError(f"{path}: expected a pickled dict (poselib SkeletonMotion), got an array of shape {result.shape}")
        (shape, _, _), _ = result
        if shape != ():
            raise MotionError(f"{path}: expected a pickled dict (poselib SkeletonMotion), got an object array of shape {shape}")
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
