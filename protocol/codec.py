"""Wire value kinds and msgpack framing: how one field is checked, normalised and written.

A message field is declared with one of the kinds below. Each kind ``coerce``s a value (from a local
constructor or from a decoded msgpack map) into its canonical Python form or raises ``ProtocolError``,
and turns the canonical form back into msgpack-ready data with ``to_wire``. Floats travel as msgpack
float 64 (IEEE 754 binary64, big-endian), so they round-trip bit for bit; vectors travel as (nested)
msgpack arrays of floats. The message layer (messages.py) builds on this; nothing here knows a message.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Mapping
from typing import Any

import msgpack
import numpy as np

_INT_LIMIT = 2**63
"""Integers must fit a msgpack int 64 (signed), whatever language reads them."""

Shape = tuple[int | None, ...]
"""An array shape; ``None`` marks a dimension whose length the message decides (K obstacles, T tasks)."""


class ProtocolError(ValueError):
    """A payload that is not a valid message of this protocol.

    Attributes:
        reason: one line saying what is wrong, naming the field when there is one.
        kind: the class of the problem: ``"encoding"`` (not msgpack), ``"envelope"`` (not a map, or no
            usable ``v``/``type``), ``"version"``, ``"type"`` (unknown or unexpected message type),
            ``"fields"`` (missing or extra fields), ``"value"`` (wrong type, shape, range or a
            non-finite number) or ``"robot_id"`` (outside ``0 <= id < n_robots``).
    """

    def __init__(self, reason: str, kind: str = "value") -> None:
        super().__init__(reason)
        self.reason = reason
        self.kind = kind


def _type_name(value: Any) -> str:
    return type(value).__name__


def _is_integer(value: Any) -> bool:
    if type(value) is int:  # the common case first: these checks run for every field of every message
        return True
    return isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))


def _is_flag(value: Any) -> bool:
    return isinstance(value, (bool, np.bool_))


def _is_number(value: Any) -> bool:
    return type(value) is float or _is_integer(value) or isinstance(value, np.floating)


class FieldKind(ABC):
    """How one message field is validated and written on the wire."""

    @abstractmethod
    def coerce(self, name: str, value: Any) -> Any:
        """Validate ``value`` for field ``name`` and return its canonical form.

        Raises:
            ProtocolError: (kind ``"value"``) naming the field and the problem.
        """

    def to_wire(self, value: Any) -> Any:
        """The canonical value as msgpack-ready data (the identity for scalars)."""
        return value


class Integer(FieldKind):
    """An integer with a lower bound, at most 2**63 - 1; msgpack int on the wire."""

    def __init__(self, minimum: int = 0) -> None:
        self.minimum = minimum

    def coerce(self, name: str, value: Any) -> int:
        if type(value) is int and self.minimum <= value < _INT_LIMIT:  # the common case, checked first
            return value
        if not _is_integer(value):
            raise ProtocolError(f"field {name!r}: expected an integer, got {_type_name(value)}")
        if not self.minimum <= int(value) < _INT_LIMIT:
            raise ProtocolError(f"field {name!r}: {int(value)} is outside [{self.minimum}, 2**63)")
        return int(value)


class Real(FieldKind):
    """A finite real number; msgpack float 64 on the wire (integers are accepted and converted).

    With ``optional=True`` the value may also be absent: None, msgpack nil on the wire.
    """

    def __init__(self, optional: bool = False) -> None:
        self.optional = optional

    def coerce(self, name: str, value: Any) -> float | None:
        if type(value) is float and math.isfinite(value):  # the common case, checked first
            return value
        if value is None and self.optional:
            return None
        if not _is_number(value):
            raise ProtocolError(f"field {name!r}: expected a number, got {_type_name(value)}")
        number = float(value)
        if not math.isfinite(number):
            raise ProtocolError(f"field {name!r}: {number} is not finite")
        return number


class Flag(FieldKind):
    """A boolean; msgpack true/false on the wire."""

    def coerce(self, name: str, value: Any) -> bool:
        if not isinstance(value, (bool, np.bool_)):
            raise ProtocolError(f"field {name!r}: expected a boolean, got {_type_name(value)}")
        return bool(value)


class Text(FieldKind):
    """A UTF-8 string, optionally one of a fixed set; msgpack str on the wire."""

    def __init__(self, choices: tuple[str, ...] | None = None) -> None:
        self.choices = choices

    def coerce(self, name: str, value: Any) -> str:
        if not isinstance(value, str):
            raise ProtocolError(f"field {name!r}: expected a string, got {_type_name(value)}")
        if self.choices is not None and value not in self.choices:
            raise ProtocolError(f"field {name!r}: {value!r} is not one of {', '.join(self.choices)}")
        return value


class RealMap(FieldKind):
    """A map from non-empty strings to finite real numbers; msgpack map of str -> float 64."""

    def coerce(self, name: str, value: Any) -> dict[str, float]:
        if not isinstance(value, Mapping):
            raise ProtocolError(f"field {name!r}: expected a map, got {_type_name(value)}")
        out = {}
        for key, number in value.items():
            if not isinstance(key, str) or not key:
                raise ProtocolError(f"field {name!r}: keys must be non-empty strings, got {key!r}")
            out[key] = Real().coerce(f"{name}.{key}", number)
        return out


class Array(FieldKind):
    """A read-only numpy array of fixed dtype and (partly) fixed shape; nested msgpack arrays on the wire.

    A float array accepts numbers (integers are converted to float64) and must be finite; a bool array
    accepts booleans only. An array of shape ``(None, 2)`` is written ``[[x0, y0], [x1, y1], ...]``.
    """

    def __init__(self, shape: Shape, dtype: type = np.float64) -> None:
        self.shape = shape
        self.dtype = np.dtype(dtype)
        kind = self.dtype.kind
        self._leaf_ok = {"f": _is_number, "i": _is_integer}.get(kind, _is_flag)
        self._what = {"f": "numbers", "i": "integers"}.get(kind, "booleans")
        self._leaf_type = {"f": float, "i": int}.get(kind, bool)
        self._allowed = {"f": "fiu", "i": "iu"}.get(kind, "b")
        self._kind = kind
        self._flat_length = shape[0] if len(shape) == 1 else -1  # -1: not flat; None: any length

    def coerce(self, name: str, value: Any) -> np.ndarray:
        if type(value) is list and self._flat_length != -1 and self._plain_leaves(value):
            # The common case, a flat list of the right Python type: its values are checked in Python,
            # cheaper than numpy for the few numbers of a pose or a command.
            self._check_leaf_values(name, value)
            array = np.array(value, dtype=self.dtype)
        else:
            array = (
                self._from_ndarray(name, value)
                if isinstance(value, np.ndarray)
                else self._from_lists(name, value)
            )
            self._check_values(name, array)
        array.setflags(write=False)
        return array

    def _check_leaf_values(self, name: str, value: list) -> None:
        if self._kind == "f" and not all(map(math.isfinite, value)):
            raise ProtocolError(f"field {name!r}: contains a non-finite number")
        if self._kind == "i" and value and not (min(value) >= 0 and max(value) < _INT_LIMIT):
            raise ProtocolError(f"field {name!r}: integers must be in [0, 2**63)")

    def _check_values(self, name: str, array: np.ndarray) -> None:
        if self.dtype.kind == "f" and not np.isfinite(array).all():
            raise ProtocolError(f"field {name!r}: contains a non-finite number")
        if self.dtype.kind == "i" and array.size and not 0 <= array.min() <= array.max() < _INT_LIMIT:
            raise ProtocolError(f"field {name!r}: integers must be in [0, 2**63)")

    def to_wire(self, value: np.ndarray) -> list:
        return value.tolist()

    def _plain_leaves(self, value: list) -> bool:
        """Whether a flat list has the declared length (if fixed) and only leaves of the array's own
        Python type (float, int or bool; no subclass): then nothing needs checking one by one."""
        if self._flat_length is not None and len(value) != self._flat_length:
            return False
        leaf = self._leaf_type
        for item in value:  # noqa: SIM110 (a plain loop: 2.5x cheaper than all() over a generator)
            if type(item) is not leaf:
                return False
        return True

    def _from_ndarray(self, name: str, value: np.ndarray) -> np.ndarray:
        if value.dtype.kind not in self._allowed:
            raise ProtocolError(f"field {name!r}: expected an array of {self._what}, got dtype {value.dtype}")
        self._check_shape(name, value.shape)
        return np.array(value, dtype=self.dtype)

    def _from_lists(self, name: str, value: Any) -> np.ndarray:
        self._check_nested(name, value, self.shape)
        try:
            array = np.array(value, dtype=self.dtype)
        except OverflowError:  # an integer too large for int64 or float64 (msgpack carries up to 2**64)
            wanted = "integers in [0, 2**63)" if self.dtype.kind == "i" else "finite numbers"
            raise ProtocolError(f"field {name!r}: expected {wanted}, got an integer out of range") from None
        # reshape gives an empty (0, 2) array its declared rank, which np.array([]) alone loses.
        return array.reshape((-1, *self.shape[1:]))

    def _check_nested(self, name: str, value: Any, shape: Shape) -> None:
        if not isinstance(value, (list, tuple)):
            wanted = _shape_text(self.shape)
            raise ProtocolError(
                f"field {name!r}: expected an array of shape {wanted}, got {_type_name(value)}"
            )
        if shape[0] is not None and len(value) != shape[0]:
            raise ProtocolError(
                f"field {name!r}: expected shape {_shape_text(self.shape)}, got length {len(value)}"
            )
        if len(shape) > 1:
            for item in value:
                self._check_nested(name, item, shape[1:])
            return
        for item in value:
            if not self._leaf_ok(item):
                raise ProtocolError(f"field {name!r}: expected {self._what}, got {_type_name(item)}")

    def _check_shape(self, name: str, shape: tuple[int, ...]) -> None:
        if shape == self.shape:
            return
        fits = len(shape) == len(self.shape) and all(
            want is None or want == got for want, got in zip(self.shape, shape, strict=True)
        )
        if not fits:
            raise ProtocolError(f"field {name!r}: expected shape {_shape_text(self.shape)}, got {shape}")


def _shape_text(shape: Shape) -> str:
    return (
        "("
        + ", ".join("n" if dim is None else str(dim) for dim in shape)
        + (",)" if len(shape) == 1 else ")")
    )


def pack(data: Mapping[str, Any]) -> bytes:
    """Serialise a map of msgpack-ready values; floats are always written as float 64."""
    return msgpack.packb(data, use_bin_type=True, use_single_float=False)


MAX_PAYLOAD_BYTES = 1 << 20
"""The longest payload a receiver reads, bytes (1 MiB; a scenario reply may be ``MAX_SCENARIO_BYTES``): far
above any message of a swarm of thousands, and a bound on what a foreign payload can make a receiver
build (50 MB of msgpack floats took 1 GB to decode)."""

MAX_SCENARIO_BYTES = 16 << 20
"""The longest scenario reply a robot reads, bytes (16 MiB)."""


def _unique_keys(pairs: list[tuple[Any, Any]]) -> dict[Any, Any]:
    """A msgpack map's pairs as a dict, refusing a repeated key (else the last value would win where
    another reader might keep the first: the same bytes would be two different messages)."""
    data = dict(pairs)
    if len(data) != len(pairs):
        seen: set = set()
        repeated = next(key for key, _ in pairs if key in seen or seen.add(key))
        raise ProtocolError(f"a map repeats the key {repeated!r}", "encoding")
    return data


def unpack_map(payload: bytes | bytearray | memoryview, limit: int = MAX_PAYLOAD_BYTES) -> dict[str, Any]:
    """Parse a payload that must be exactly one msgpack map with string keys, none repeated in any map
    of it, of at most ``limit`` bytes.

    Raises:
        ProtocolError: kind ``"encoding"`` if the bytes are more than ``limit``, not one msgpack object,
            or hold a map with a repeated key; ``"envelope"`` if the object is not a map.
    """
    if len(payload) > limit:
        raise ProtocolError(f"payload of {len(payload)} bytes, over the limit of {limit}", "encoding")
    try:
        data = msgpack.unpackb(
            payload, raw=False, strict_map_key=True, use_list=True, object_pairs_hook=_unique_keys
        )
    except ProtocolError:
        raise
    except Exception as error:  # msgpack raises several unrelated types for malformed input
        detail = f"{type(error).__name__}: {error}" if str(error) else type(error).__name__
        raise ProtocolError(f"payload is not valid msgpack ({detail})", "encoding") from None
    if not isinstance(data, dict):
        raise ProtocolError(f"payload is a msgpack {_type_name(data)}, not a map", "envelope")
    return data


def peek_map(payload: bytes | bytearray | memoryview) -> dict[str, Any] | None:
    """The map ``unpack_map`` would return, or None where it would raise (without saying why). Only the
    outer map is checked for a repeated key (by the count in its header): the fast readers that use
    this take only flat maps and leave anything else to ``unpack_map``."""
    if len(payload) > MAX_PAYLOAD_BYTES:
        return None
    try:
        data = msgpack.unpackb(payload, raw=False, strict_map_key=True, use_list=True)
    except Exception:  # as in unpack_map
        return None
    return data if type(data) is dict and len(data) == _map_length(payload) else None


def _map_length(payload: bytes | bytearray | memoryview) -> int:
    """The number of pairs the header of the msgpack map at the start of ``payload`` announces."""
    head = payload[0]
    if head & 0xF0 == 0x80:  # fixmap
        return head & 0x0F
    size = {0xDE: 2, 0xDF: 4}[head]  # map 16, map 32 (a dict was decoded: nothing else)
    return int.from_bytes(payload[1 : 1 + size], "big")
