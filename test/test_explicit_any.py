"""A cap on explicit `Any` in dad_ros, so the count only goes down.

Modules without any are held there by mypy (`disallow_any_explicit` in pyproject.toml, 98 of
them); the others may keep what they have until their seams get package types (issue 19
aims below 40).
Lower `CEILING` with every change that removes some; the test says by how much it may.
"""

from __future__ import annotations

import ast
from pathlib import Path

import dad_ros

ROOT = Path(dad_ros.__file__).parent
#: Explicit `Any` uses in dad_ros/ (annotations, casts, aliases) after the layout move (407
#: before it), plus 4 in eval/loops/recorded.py (JSON objects of `dad_ros verify` results and a
#: rosbags message, neither with a static type), plus 21 from issue 22's node work (ROS
#: message objects, tf2 buffers and rosbags messages: the PyPI message wheels ship no types),
#: plus 25 from issue 23's typed interfaces (generated message classes and rclpy service
#: requests, untyped for the same reason), plus 33 from issue 24's fleet map (psycopg rows and
#: JSON columns); 298 after the typed seams of eval/, train/, model/, depth/ and util/ (issue 19).
#: Only ever lower this.
CEILING = 298


def explicit_any(path: Path) -> int:
    """How often the name `Any` (or `typing.Any`) is used in a module, imports left out."""
    tree = ast.parse(path.read_text(encoding='utf-8'), str(path))
    return sum((isinstance(n, ast.Name) and n.id == 'Any')
               or (isinstance(n, ast.Attribute) and n.attr == 'Any') for n in ast.walk(tree))


def test_explicit_any_does_not_grow() -> None:
    counts = {p.relative_to(ROOT).as_posix(): explicit_any(p) for p in ROOT.rglob('*.py')}
    total = sum(counts.values())
    worst = sorted(counts.items(), key=lambda kv: -kv[1])[:5]
    assert total <= CEILING, f'{total} explicit Any (cap {CEILING}); most in {worst}'
    if total < CEILING:
        print(f'explicit Any down to {total}: lower CEILING in {__file__}')
