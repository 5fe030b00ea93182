"""JSON-lines files (one JSON object per line, blank lines ignored), read one way everywhere.

Edges, candidates, candidate logs and verification pairs are all JSON lines; a bad line is named
by file and line number in one message a user can act on. Callers that reject a bad line
instead of the whole file (`dad_ros verify`) use `parse_json_object` per line.
"""

from __future__ import annotations

import json
from pathlib import Path

from dad_ros.errors import DadRosError
from dad_ros.util.atomic import PathLike
from dad_ros.util.jsontypes import JsonDict


class JsonLineError(DadRosError, ValueError):
    """A JSON-lines file that cannot be read, or a line that is not one JSON object."""


def parse_json_object(text: str) -> JsonDict:
    """The JSON object on one line.

    Raises:
        JsonLineError: not JSON (with the parser's reason and column), or not an object.

    """
    try:
        value = json.loads(text)
    except json.JSONDecodeError as err:
        raise JsonLineError(f'not a JSON line ({err.msg} at column {err.colno})') from None
    if not isinstance(value, dict):
        raise JsonLineError(f'expected a JSON object per line, got {type(value).__name__}')
    return value


def read_text_lines(path: PathLike, what: str = '') -> list[str]:
    """The lines of a UTF-8 text file (`what` names it in messages: 'pairs file').

    Raises:
        JsonLineError: the file is missing, unreadable or not UTF-8 (names the file).

    """
    path = Path(path)
    try:
        return path.read_text(encoding='utf-8').splitlines()
    except (OSError, UnicodeDecodeError) as err:
        why = getattr(err, 'strerror', None) or str(err)
        raise JsonLineError(f'cannot read {what + " " if what else ""}{path}: {why}') from None


def read_jsonl(path: PathLike) -> list[JsonDict]:
    """Every object of a JSON-lines file, in order (blank lines skipped).

    Raises:
        JsonLineError: an unreadable file, or a bad line (`PATH:LINE: why`).

    """
    out = []
    for number, line in enumerate(read_text_lines(path), start=1):
        if not line.strip():
            continue
        try:
            out.append(parse_json_object(line))
        except JsonLineError as err:
            raise JsonLineError(f'{path}:{number}: {err}') from None
    return out
