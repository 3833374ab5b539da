"""Pickles read as data: an opcode walker that builds the values itself and never unpickles.

A pickle is a program: its opcodes name classes and functions and hand them arguments, and a
restricted unpickler still passes file-chosen state to whatever it admits (numpy's dtype
``__setstate__``, torch's rebuild functions). :class:`PickleReader` instead tokenises the
stream with :func:`pickletools.genops` and interprets each opcode here: None, bools, 64-bit
integers, floats, strings, bytes, lists, dicts and tuples are made directly; every name the
file refers to becomes an inert :class:`Name` that only a format's reader interprets, in its
:meth:`~PickleReader.call`, :meth:`~PickleReader.build` and :meth:`~PickleReader.persistent`.

Two formats use it: AMP motion ``.npy`` files (:mod:`racon_warp.motion.formats.amp_npy`, numpy
arrays from their raw bytes) and checkpoints (:mod:`racon_warp.learning.checkpoint`, torch
tensors from the archive's storage records). Both refuse a list or dict referenced twice (their
writers never share one, and a shared container lets a small file expand) and budget nesting
depth and the number of values built, counting a value referenced again by its size.
"""

from __future__ import annotations

import io
import pickletools
import reprlib
from typing import ClassVar

from ..errors import RaconError

_VALUE_OPS = {
    "NONE", "NEWTRUE", "NEWFALSE", "INT", "BININT", "BININT1", "BININT2", "LONG", "LONG1", "LONG4", "FLOAT", "BINFLOAT",
    "UNICODE", "SHORT_BINUNICODE", "BINUNICODE", "BINUNICODE8", "SHORT_BINBYTES", "BINBYTES", "BINBYTES8", "BYTEARRAY8",
}  # fmt: skip
"""Opcodes that push their argument: None, bools, numbers, strings and bytes."""
_CONSTANTS = {"NONE": None, "NEWTRUE": True, "NEWFALSE": False}
_TUPLE_SIZES = {"EMPTY_TUPLE": 0, "TUPLE1": 1, "TUPLE2": 2, "TUPLE3": 3}


class _Brief(reprlib.Repr):
    """:func:`repr` cut short before it is built: a file's values are quoted in error messages,
    and the full repr of a gigabyte string would take gigabytes."""

    def __init__(self):
        super().__init__()  # Python 3.11's takes no limits
        self.maxlevel, self.maxtuple, self.maxlist, self.maxdict, self.maxstring, self.maxother, self.maxlong = (
            4,
            8,
            8,
            6,
            60,
            60,
            40,
        )

    def repr_bytes(self, x: bytes, level: int) -> str:  # reprlib would repr the whole of it
        return repr(x[: self.maxstring]) + ("..." if len(x) > self.maxstring else "")


brief = _Brief().repr
"""A short repr of a value read from a file, for error messages."""


def same(value, expected) -> bool:
    """``value == expected`` for plain values and tuples of them, types included, without asking
    an array or pseudo-object to compare itself."""
    if isinstance(expected, tuple):
        return (
            isinstance(value, tuple)
            and len(value) == len(expected)
            and all(same(v, e) for v, e in zip(value, expected, strict=True))
        )
    return type(value) is type(expected) and value == expected


def flag(value) -> bool:
    """A pickled bool, which older writers may store as 0 or 1."""
    return type(value) in (bool, int) and value in (0, 1)


class Pseudo:
    """What the reader holds in place of an object the pickle describes but only a format's
    reader may interpret (a class reference, an array or storage waiting for its data). Never a
    value of the result: a container refuses to hold one."""

    what = "object"

    def __repr__(self) -> str:  # error messages quote them
        return f"<{self.what}>"


class Name(Pseudo):
    """An admitted global, by the reader's own name for it (``"OrderedDict"``, ``"dtype"``): only
    the format's reader calls it, nothing is imported."""

    def __init__(self, name: str):
        self.name, self.what = name, f"reference to {name}"

    def __repr__(self) -> str:
        return f"<{self.name}>"


class PickleReader:
    """Builds the value of a pickle by walking its opcodes; a format subclasses it.

    The subclass states which globals it admits (:attr:`admitted`: ``(module, name)`` to its own
    name for it), what they do (:meth:`call` for REDUCE, :meth:`build` for BUILD,
    :meth:`persistent` for persistent references), which values may not be referenced twice
    (:attr:`unshared`, besides lists and dicts) and how its errors read (:meth:`refuse` for what
    the format does not admit, :meth:`garbled` for a stream that is not a pickle). Every other
    opcode is refused: no code runs and nothing the file says reaches another library.
    """

    admitted: ClassVar[dict[tuple[str, str], str]] = {}
    unshared: ClassVar[tuple[type, ...]] = ()

    def __init__(self, *, max_depth: tuple[int, str], max_items: tuple[int, str]):
        """``max_depth`` and ``max_items``: the budgets, with the names of the constants that
        hold them (for the error messages)."""
        self.max_depth, self.max_items = max_depth, max_items
        self.stack: list = []
        self.marks: list[int] = []
        self.memo: dict = {}
        self.meta: dict[int, list] = {}
        """id of each list, dict and tuple, set when the reader makes it -> [nesting depth, weight
        when referenced again (None: not shareable), holds only data (no pseudo-object)]."""
        self.items = 0

    # -- what a format defines ----------------------------------------------------------------
    def refuse(self, what: str) -> RaconError:
        raise NotImplementedError

    def garbled(self, what: str) -> RaconError:
        raise NotImplementedError

    def call(self, func: Name, args: tuple):
        """REDUCE: ``func(*args)`` for an admitted name, interpreted by the format."""
        raise NotImplementedError

    def build(self, obj, state):
        """BUILD: ``obj`` given ``state``, interpreted by the format."""
        raise NotImplementedError

    def persistent(self, pid):
        """BINPERSID: the object a persistent id stands for."""
        raise self.refuse("pickled persistent reference")

    def describe(self, value) -> str:
        """What ``value`` is, for an error message."""
        return getattr(value, "what", type(value).__name__)

    def finish(self, result):
        """The value STOP returns, from what is on the stack."""
        return result

    # -- the walk -----------------------------------------------------------------------------
    def read(self, body: bytes):
        try:
            for op, arg, pos in pickletools.genops(io.BytesIO(body)):
                self.charge(1)
                name = op.name
                if name == "STOP":
                    result = self.pop()
                    if self.stack or self.marks:
                        raise self.garbled(f"{len(self.stack)} values left on the stack at byte {pos}")
                    return self.finish(result)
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
                    n = _TUPLE_SIZES.get(name)
                    self.stack.append(
                        self.tuple(self.pop_mark() if n is None else [self.pop() for _ in range(n)][::-1])
                    )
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
                    args, func = self.pop(), self.pop()
                    if not isinstance(func, Name) or not isinstance(args, tuple):
                        raise self.garbled(f"REDUCE of a {type(func).__name__} with {type(args).__name__} arguments")
                    self.stack.append(self.call(func, args))
                elif name == "BUILD":
                    state = self.pop()
                    self.stack.append(self.build(self.pop(), state))
                elif name in ("PERSID", "BINPERSID"):
                    self.stack.append(self.persistent(self.pop() if name == "BINPERSID" else arg))
                else:
                    raise self.refuse(f"pickle opcode {name} at byte {pos}")
        except ValueError as e:  # what genops raises for unknown opcodes and arguments cut short; not ours
            if isinstance(e, RaconError):
                raise
            raise self.garbled(f"{type(e).__name__}: {e}") from None
        raise self.garbled("no STOP opcode")

    # -- the stack and the budgets ------------------------------------------------------------
    def charge(self, n: int) -> None:
        self.items += n
        if self.items > self.max_items[0]:
            raise self.refuse(f"builds more than the {self.max_items[0]} values accepted ({self.max_items[1]})")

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
            raise self.refuse(
                f"a {self.describe(value)} referenced twice (our writers write each list, dict and array once)"
            )
        self.charge(weight)
        return value

    def weight(self, value) -> int | None:
        """What referencing ``value`` again costs (:attr:`max_items`), or None where it may not be
        shared: a mutable container (items may be added after it is referenced, so its cost is
        not known) or one of :attr:`unshared`."""
        if isinstance(value, list | dict | tuple):
            return self.meta[id(value)][1]
        if isinstance(value, str | bytes):
            return 1 + len(value) // 8
        if isinstance(value, self.unshared):
            return None
        return 1

    def depth_checked(self, depth: int) -> int:
        if depth > self.max_depth[0]:
            raise self.refuse(
                f"nests containers deeper than the {self.max_depth[0]} levels accepted ({self.max_depth[1]})"
            )
        return depth

    # -- values and containers ----------------------------------------------------------------
    def value(self, name: str, arg):
        if name in _CONSTANTS:  # genops gives these no argument
            return _CONSTANTS[name]
        if isinstance(arg, int) and not isinstance(arg, bool) and not -(1 << 63) <= arg < 1 << 64:
            raise self.refuse(f"an integer of {arg.bit_length()} bits (at most 64 are read)")
        return bytes(arg) if name == "BYTEARRAY8" else arg

    def new(self, container):
        """Register a list or dict the reader made (a format's dict subclass too)."""
        self.meta[id(container)] = [1, None, True]
        return container

    def tuple(self, content: list) -> tuple:
        metas = [self.meta[id(v)] if isinstance(v, list | dict | tuple) else None for v in content]
        depth = self.depth_checked(1 + max((m[0] for m in metas if m), default=0))
        weights = [self.weight(v) for v in content]
        weight = None if None in weights else 1 + sum(weights)
        plain = all((m[2] if m else not isinstance(v, Pseudo)) for v, m in zip(content, metas, strict=True))
        result = tuple(content)
        self.meta[id(result)] = [depth, weight, plain]
        return result

    def plain(self, value) -> bool:
        """Whether ``value`` is data (no pseudo-object inside), so that a container may hold it."""
        return not isinstance(value, Pseudo) and not (isinstance(value, tuple) and not self.meta[id(value)][2])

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
                    raise self.refuse(f"a dict key of type {type(k).__name__} (keys are strings or integers)")
        else:
            raise self.garbled(f"items added to a {getattr(container, 'what', type(container).__name__)}")
        meta = self.meta[id(container)]
        for v in values:
            if not self.plain(v):
                what = "tuple of unbuilt objects" if isinstance(v, tuple) else self.describe(v)
                raise self.refuse(f"a {what} inside a {type(container).__name__}")
            if isinstance(v, list | dict | tuple):
                meta[0] = max(meta[0], 1 + self.meta[id(v)][0])
        self.depth_checked(meta[0])
        if isinstance(container, list):
            container.extend(values)
        else:
            container.update(zip(keys, values, strict=True))

    def name(self, module: str, attr: str) -> Name:
        name = self.admitted.get((module, attr))
        if name is None:
            raise self.refuse(f"pickled object of type {module}.{attr}")
        return Name(name)


__all__ = ["Name", "PickleReader", "Pseudo", "brief", "flag", "same"]
