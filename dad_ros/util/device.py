"""Turn a device setting (cpu, cuda, cuda:N, auto) into a torch device, or say why it cannot be."""

from __future__ import annotations

from typing import TYPE_CHECKING

from dad_ros.errors import ConfigError

if TYPE_CHECKING:
    import torch



def is_device_name(name: object) -> bool:
    """Whether `name` is a device setting: cpu, cuda, cuda:N (N a GPU index) or auto."""
    if not isinstance(name, str):
        return False
    index = name[len('cuda:'):] if name.startswith('cuda:') else None
    return name in ('cpu', 'cuda', 'auto') or (index is not None and index.isdigit())


class DeviceChoices(tuple[str, ...]):
    """The device settings as listed for people (cuda:N a pattern); `in` accepts every cuda:N.

    Choice lists (argparse's `choices`, a node parameter's) test membership with `in` and show
    the list by iterating it, so one value serves both and a second GPU can be picked.
    """

    def __contains__(self, name: object) -> bool:
        return is_device_name(name)


CHOICES = DeviceChoices(('cpu', 'cuda', 'cuda:N', 'auto'))


def resolve_device(name: str) -> torch.device:
    """'auto' -> cuda when torch sees a GPU, else cpu; cuda without one is a ConfigError.

    Raises:
        ConfigError: an unknown name, or cuda (or cuda:N) on a machine without that GPU.

    """
    import torch

    if name == 'auto':
        return torch.device('cuda' if torch.cuda.is_available() else 'cpu')
    if not is_device_name(name):
        raise ConfigError(f'device must be cpu, cuda, cuda:N or auto, got {name!r}')
    if name.startswith('cuda'):
        if not torch.cuda.is_available():
            raise ConfigError(f'device {name} was asked for but torch sees no CUDA GPU; '
                              'use cpu or auto')
        index = name.partition(':')[2]
        if index and int(index) >= torch.cuda.device_count():
            raise ConfigError(f'device {name}: this machine has {torch.cuda.device_count()} '
                              'CUDA device(s)')
    return torch.device(name)
