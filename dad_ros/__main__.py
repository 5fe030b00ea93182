"""`python -m dad_ros` is the `dad_ros` console script."""

import sys

from dad_ros.cli import main

sys.exit(main())
