"""Turn rosbags-deserialised messages into rclpy messages, field by field, for any type.

rosbags gives dataclasses named like the ROS types (`sensor_msgs/msg/Image`) with the same field
names; rclpy classes describe their fields in `SLOT_TYPES`. Walking both by name converts any
message the installed ROS packages define, so `dad_ros play` needs no per-type code. Numeric
sequences go through `array.array` from raw bytes, so a 640x480 image costs one copy.
"""

from __future__ import annotations

import array
import importlib
from collections.abc import Callable, Iterable
from typing import SupportsInt, TypeVar

import numpy as np
from rosidl_parser.definition import (
    AbstractNestedType,
    AbstractType,
    Array,
    BasicType,
    NamespacedType,
)

from dad_ros.errors import BagDataError

#: rosidl basic type -> (array.array typecode, numpy dtype) for numeric sequences.
_TYPECODES = {
    'uint8': ('B', np.uint8), 'int8': ('b', np.int8),
    'char': ('B', np.uint8), 'uint16': ('H', np.uint16), 'int16': ('h', np.int16),
    'uint32': ('I', np.uint32), 'int32': ('i', np.int32), 'uint64': ('Q', np.uint64),
    'int64': ('q', np.int64), 'float': ('f', np.float32), 'double': ('d', np.float64),
}

_CLASSES: dict[str, type[object]] = {}

#: An rclpy message instance being filled (generated classes share no base but `object`).
M = TypeVar('M')
#: Turns one rosbags field value into what the rclpy field accepts.
Converter = Callable[[object], object]


def message_class(msgtype: str) -> type[object]:
    """Return the rclpy class of a ROS type name such as `sensor_msgs/msg/Image` (cached)."""
    cls = _CLASSES.get(msgtype)
    if cls is not None:
        return cls
    parts = msgtype.split('/')
    if len(parts) == 2:  # ROS 1 style 'pkg/Type'
        parts = [parts[0], 'msg', parts[1]]
    if len(parts) != 3:
        raise BagDataError(f'cannot map message type {msgtype!r} to a ROS 2 class')
    package, kind, name = parts
    try:
        cls = getattr(importlib.import_module(f'{package}.{kind}'), name)
    except (ImportError, AttributeError):
        msg = (f'message type {msgtype} is not installed for rclpy (no {package}.{kind}.{name}); '
               'skip its topic or install the package')
        raise BagDataError(msg) from None
    _CLASSES[msgtype] = cls
    return cls


def _nested_class(definition: NamespacedType) -> type[object]:
    return message_class('/'.join([*definition.namespaces, definition.name]))


def _items(values: object) -> Iterable[object]:
    """A sequence field's values (rosbags gives lists or numpy arrays)."""
    if not isinstance(values, Iterable):
        raise TypeError(f'sequence field: expected a list or array, got {type(values).__name__}')
    return values


def _sequence_setter(value_type: AbstractType, fixed: bool) -> Converter:
    if isinstance(value_type, NamespacedType):
        cls = _nested_class(value_type)
        return lambda values: [to_rclpy_as(v, cls) for v in _items(values)]
    if isinstance(value_type, BasicType) and value_type.typename == 'octet':
        return lambda values: [_octet(v) for v in _items(values)]
    if isinstance(value_type, BasicType) and value_type.typename in _TYPECODES:
        code, dtype = _TYPECODES[value_type.typename]
        if fixed:  # rclpy stores fixed-size numeric arrays as numpy arrays
            return lambda values: np.asarray(values, dtype=dtype)

        def numeric(values: object) -> array.array[int] | array.array[float]:
            if isinstance(values, (bytes, bytearray, memoryview)):
                return array.array(code, bytes(values))
            buffer = np.ascontiguousarray(values, dtype=dtype)
            out = array.array(code)
            out.frombytes(buffer.tobytes())
            return out

        return numeric
    return lambda values: list(_items(values))


def _slots(cls: type) -> list[tuple[str, AbstractType]]:
    """Field names with their rosidl definitions, as every generated rclpy class lists them."""
    fields = getattr(cls, 'get_fields_and_field_types', None)
    definitions = getattr(cls, 'SLOT_TYPES', None)
    if fields is None or definitions is None:
        raise TypeError(f'{cls.__name__} is not a generated rclpy message class')
    return list(zip(fields(), definitions, strict=True))


def _field_setters(cls: type) -> list[tuple[str, Converter | None]]:
    """(field, converter) pairs; None means 'recurse into the nested message in place'."""
    setters: list[tuple[str, Converter | None]] = []
    for name, definition in _slots(cls):
        if isinstance(definition, NamespacedType):
            setters.append((name, None))
        elif isinstance(definition, AbstractNestedType):
            fixed = isinstance(definition, Array)
            setters.append((name, _sequence_setter(definition.value_type, fixed)))
        elif isinstance(definition, BasicType) and definition.typename == 'octet':
            setters.append((name, _octet))
        else:
            setters.append((name, _scalar))
    return setters


def _octet(value: object) -> bytes:
    """Convert a `byte` field: rclpy wants 1-byte bytes, rosbags gives ints."""
    if isinstance(value, (bytes, bytearray)):
        return bytes(value)
    if not isinstance(value, SupportsInt):
        raise TypeError(f'byte field: expected an integer, got {type(value).__name__}')
    return bytes([int(value)])


def _scalar(value: object) -> object:
    if isinstance(value, np.generic):
        return value.item()
    return value


_SETTERS: dict[type, list[tuple[str, Converter | None]]] = {}


def _fill(target: M, source: object) -> M:
    cls = type(target)
    setters = _SETTERS.get(cls)
    if setters is None:
        setters = _SETTERS[cls] = _field_setters(cls)
    for name, convert in setters:
        value = getattr(source, name)
        if convert is None:
            _fill(getattr(target, name), value)
        else:
            setattr(target, name, convert(value))
    return target


def to_rclpy_as(msg: object, cls: type[M]) -> M:
    """Convert a rosbags message to an instance of rclpy class `cls`."""
    try:
        return _fill(cls(), msg)
    except (AttributeError, TypeError, ValueError, AssertionError) as err:
        msg_text = f'cannot convert a {type(msg).__name__} to {cls.__name__}: {err}'
        raise BagDataError(msg_text) from None


def to_rclpy(msg: object, msgtype: str | None = None) -> object:
    """Convert a rosbags message to the rclpy message of the same ROS type."""
    name = msgtype or getattr(msg, '__msgtype__', None)
    if not name:
        raise BagDataError(f'{type(msg).__name__} does not name its ROS message type')
    return to_rclpy_as(msg, message_class(name))
