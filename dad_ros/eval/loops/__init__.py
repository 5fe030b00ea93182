"""Loop-closure and pose-graph evaluation: candidates scored against ground truth trajectories.

`scoring` (precision/recall, operating points), `posegraph` (optimised trajectory errors),
`report` (tables and figures), `simulate` (synthetic candidate streams), `trajectory` (ground
truth), `settings` (scoring settings), `errors`.
"""
