"""Exceptions shared by every part of dad_ros.

Each subpackage raises its own subclass so callers can catch one family; the CLI turns any
DadRosError into a one-line message and a non-zero exit code.
"""


class DadRosError(Exception):
    """Base of every error dad_ros raises on purpose (bad input, bad files, bad settings)."""


class ConfigError(DadRosError):
    """A setting is out of range or inconsistent with another one."""


class CheckpointError(DadRosError):
    """A weight file is missing, unreadable, or does not match the model."""


class ModelConfigError(DadRosError):
    """A model configuration or input size the architecture cannot run."""


class ImageFormatError(DadRosError):
    """An image message or file whose encoding, size or data is unsupported or inconsistent."""


class BagDataError(DadRosError):
    """A rosbag is missing, empty, corrupt, or lacks the topics a tool needs."""


class MapError(DadRosError):
    """A descriptor map is corrupt, incompatible with the model, or cannot be written."""
