"""Static types for JSON documents, so parsed files and diagnostics cross seams without `Any`.

`JsonValue` is what `json.loads` can return; readers narrow it with `isinstance` (or the
helpers here) at the one place a file's shape is checked, and pass typed values on from there.
`JsonObject` is what a writer builds before `json.dumps`: values are `object` because the
encoder, not the type checker, decides what it accepts.
"""

from __future__ import annotations

from typing import TypeAlias

JsonScalar: TypeAlias = None | bool | int | float | str
JsonValue: TypeAlias = 'JsonScalar | list[JsonValue] | dict[str, JsonValue]'
#: One parsed JSON object (a line of a JSONL file, a manifest, a stored column).
JsonDict: TypeAlias = dict[str, JsonValue]
#: A JSON object being built for writing (diagnostics values, summaries, manifests).
JsonObject: TypeAlias = dict[str, object]


def as_dict(value: JsonValue, what: str) -> JsonDict:
    """`value` as a JSON object, or a TypeError naming `what` and the type it really was."""
    if not isinstance(value, dict):
        raise TypeError(f'{what}: expected a JSON object, got {type(value).__name__}')
    return value


def as_float(value: JsonValue, what: str) -> float:
    """`value` as a number (bools refused: JSON true is not 1.0), or a TypeError naming `what`."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise TypeError(f'{what}: expected a number, got {type(value).__name__}')
    return float(value)


def as_int(value: JsonValue, what: str) -> int:
    """`value` as an integer (bools and floats refused), or a TypeError naming `what`."""
    if isinstance(value, bool) or not isinstance(value, int):
        raise TypeError(f'{what}: expected an integer, got {type(value).__name__}')
    return value


def as_str(value: JsonValue, what: str) -> str:
    """`value` as a string, or a TypeError naming `what`."""
    if not isinstance(value, str):
        raise TypeError(f'{what}: expected a string, got {type(value).__name__}')
    return value
