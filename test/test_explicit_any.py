"""A cap on explicit `Any` in dad_ros, so the count only goes down.

mypy refuses explicit `Any` in dad_ros/ (`disallow_any_explicit` in pyproject.toml) but for a
short allow-list there; the few left each carry a `# Any: <reason>` comment saying why no
package type fits (issue 19 asked for under 40).
Lower `CEILING` with every change that removes some; the test says by how much it may.
"""

from __future__ import annotations

import ast
from pathlib import Path

import dad_ros

ROOT = Path(dad_ros.__file__).parent
#: Explicit `Any` uses in dad_ros/ (annotations, casts, aliases): 470 before issue 19's typed
#: seams (ROS message classes, rclpy, rosbags, faiss and psycopg types, JSON types from
#: util/jsontypes.py, TypedDicts, Protocols for OpenVINO and onnxruntime objects, NDArray).
#: Only ever lower this.
CEILING = 8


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
