"""Retrieval evaluation: the WildCross intra/inter protocol, its runner and its report."""
