"""Preprocessed frames cached on disk for training and evaluation.

It sits above `dad_ros.data` (frames) and `dad_ros.model` (the preprocessor that makes the
tensors), so neither of those needs the other's upper half.
"""
