"""A fleet map writer for the durability tests: prints each keyframe id once its add returned.

Usage: python fleet_writer.py URI ROBOT DIM. Adds keyframes with ~300 KB of features until it
is killed or the server goes away; a printed line is an acknowledged (committed) keyframe.
"""

from __future__ import annotations

import sys

import numpy as np

from dad_ros.mapping.postgres import PostgresMap

FEATURE_BYTES = 300_000


def main(uri: str, robot: str, dim: int) -> int:
    rng = np.random.default_rng(abs(hash(robot)) % 2**32)
    with PostgresMap.open(uri, dim, robot=robot) as fleet:
        for i in range(100_000):
            blob = rng.bytes(FEATURE_BYTES)
            key = fleet.add(rng.standard_normal(dim), float(i), attachments={'features': blob})
            print(key, len(blob), blob[:8].hex(), flush=True)
    return 0


if __name__ == '__main__':
    sys.exit(main(sys.argv[1], sys.argv[2], int(sys.argv[3])))
