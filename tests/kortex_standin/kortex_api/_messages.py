"""Stand-in for protobuf messages: the field names of Kinova's .proto files, protobuf's strictness.

Like protobuf: unknown field names raise AttributeError, scalar fields check their type (and
unsigned fields their range), ``float`` fields keep float32 precision, composite and repeated
fields cannot be assigned, repeated composite fields grow with ``add()``. Enums are
:class:`EnumType` objects (``Value``/``Name``) whose values the ``*_pb2`` modules also export as
module-level constants.
"""

from __future__ import annotations

import math
import struct

FLOAT, DOUBLE, UINT32, INT32, STRING, BOOL = "float", "double", "uint32", "int32", "string", "bool"
_DEFAULTS = {FLOAT: 0.0, DOUBLE: 0.0, UINT32: 0, INT32: 0, STRING: "", BOOL: False}


def _float32(x: float) -> float:
    return struct.unpack("f", struct.pack("f", x))[0] if math.isfinite(x) and abs(x) < 3.4e38 else float(x)


def _check(msg: str, name: str, kind, value):
    if kind in (FLOAT, DOUBLE):
        if type(value) not in (int, float) and not isinstance(value, float):
            raise TypeError(f"{msg}.{name}: {value!r} has type {type(value).__name__}, but expected float")
        return _float32(float(value)) if kind == FLOAT else float(value)
    if kind in (UINT32, INT32) or isinstance(kind, EnumType):
        if type(value) is not int:
            raise TypeError(f"{msg}.{name}: {value!r} has type {type(value).__name__}, but expected int")
        lo, hi = (0, 2**32 - 1) if kind == UINT32 else (-(2**31), 2**31 - 1)
        if not lo <= value <= hi:
            raise ValueError(f"{msg}.{name}: value out of range: {value}")
        return value
    if kind == STRING:
        if not isinstance(value, str):
            raise TypeError(f"{msg}.{name}: {value!r} is not a str")
        return value
    if kind == BOOL:
        return bool(value)
    raise AttributeError(f"Assignment not allowed to composite field {name!r} in protocol message object")


class EnumType:
    """A protobuf enum wrapper: ``Value(name)``, ``Name(number)``, ``keys()``, ``values()``."""

    def __init__(self, name: str, values: dict[str, int]):
        self.name, self._values = name, dict(values)
        self._names = {v: k for k, v in values.items()}

    def Value(self, name: str) -> int:
        if name not in self._values:
            raise ValueError(f"Enum {self.name} has no value defined for name {name!r}")
        return self._values[name]

    def Name(self, number: int) -> str:
        if number not in self._names:
            raise ValueError(f"Enum {self.name} has no name defined for value {number!r}")
        return self._names[number]

    def keys(self):
        return list(self._values)

    def values(self):
        return list(self._values.values())

    def items(self):
        return list(self._values.items())


class Repeated(list):
    """A repeated composite field."""

    def __init__(self, cls):
        super().__init__()
        self._cls = cls

    def add(self, **fields):
        item = self._cls(**fields)
        self.append(item)
        return item


class RepeatedScalar(list):
    """A repeated scalar field: ``append``/``extend`` check each value as protobuf does."""

    def __init__(self, kind):
        super().__init__()
        self._kind = kind

    def append(self, value):
        super().append(_check("repeated", "value", self._kind, value))

    def extend(self, values):
        for value in values:
            self.append(value)


class Message:
    """Base of the stand-in messages; subclasses list ``FIELDS = {name: kind}``.

    A kind is a scalar kind name, an :class:`EnumType`, a Message subclass (sub-message),
    ``[Message subclass]`` (repeated composite) or ``[scalar kind]`` (repeated scalar).
    """

    FIELDS: dict = {}

    def __init__(self, **fields):
        for name, kind in self.FIELDS.items():
            if isinstance(kind, list):
                value = Repeated(kind[0]) if isinstance(kind[0], type) else RepeatedScalar(kind[0])
            elif isinstance(kind, type) and issubclass(kind, Message):
                value = kind()
            else:
                value = 0 if isinstance(kind, EnumType) else _DEFAULTS[kind]
            object.__setattr__(self, name, value)
        for name, value in fields.items():
            setattr(self, name, value)

    def __setattr__(self, name, value):
        kind = self.FIELDS.get(name)
        if kind is None:
            raise AttributeError(f"Protocol message {type(self).__name__} has no {name!r} field.")
        if isinstance(kind, list) or (isinstance(kind, type) and issubclass(kind, Message)):
            raise AttributeError(f"Assignment not allowed to field {name!r} in protocol message object.")
        object.__setattr__(self, name, _check(type(self).__name__, name, kind, value))

    def copy(self) -> Message:
        """A deep copy (what the wire would carry)."""
        new = type(self)()
        for name, kind in self.FIELDS.items():
            value = getattr(self, name)
            if isinstance(kind, list):
                target = getattr(new, name)
                for item in value:
                    target.append(item.copy() if isinstance(item, Message) else item)
            elif isinstance(kind, type) and issubclass(kind, Message):
                object.__setattr__(new, name, value.copy())
            else:
                object.__setattr__(new, name, value)
        return new

    def __eq__(self, other):
        return type(self) is type(other) and all(getattr(self, n) == getattr(other, n) for n in self.FIELDS)

    def __repr__(self):
        body = ", ".join(f"{n}={getattr(self, n)!r}" for n in self.FIELDS)
        return f"{type(self).__name__}({body})"
