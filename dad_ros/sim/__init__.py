"""The synthetic lab: a procedural forest written as bags, and RGB-D pairs to tune verification.

Test and tuning material, not part of the node's runtime: `forest` builds the world and its
traversals (`dad_ros synth`), `pairs` renders verification pairs with a known transform from it,
`evaluate` scores the verifier on them. Names load on first use, so `import dad_ros.sim` stays
cheap.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from dad_ros.util.lazy import lazy_getattr

_LAZY = {
    'Forest': 'dad_ros.sim.forest',
    'generate_traversal': 'dad_ros.sim.forest',
}

__all__ = ['Forest', 'generate_traversal']

if TYPE_CHECKING:
    from dad_ros.sim.forest import Forest, generate_traversal

__getattr__ = lazy_getattr(__name__, _LAZY)
