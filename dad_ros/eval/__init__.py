"""Evaluation in two rooms: `retrieval` (WildCross recall), `loops` (loop closures, pose graph)."""
