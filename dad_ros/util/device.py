"""Turn a device setting (cpu, cuda, cuda:N, auto) into a torch device, or say why it cannot be."""

from __future__ import annotations

from typing import TYPE_CHECKING

from dad_ros.errors import ConfigError

if TYPE_CHECKING:
    import torch

CHOICES = ('cpu', 'cuda', 'auto')


def resolve_device(name: str) -> torch.device:
    """'auto' -> cuda when torch sees a GPU, else cpu; cuda without one is a ConfigError.

    Raises:
        ConfigError: an unknown name, or cuda (or cuda:N) on a machine without that GPU.

    """
    import torch

    if name == 'auto':
        return torch.device('cuda' if torch.cuda.is_available() else 'cpu')
    if name != 'cpu' and name != 'cuda' and not name.startswith('cuda:'):
        raise ConfigError(f'device must be cpu, cuda, cuda:N or auto, got {name!r}')
    if name.startswith('cuda'):
        if not torch.cuda.is_available():
            raise ConfigError(f'device {name} was asked for but torch sees no CUDA GPU; '
                              'use cpu or auto')
        index = name.partition(':')[2]
        if index and (not index.isdigit() or int(index) >= torch.cuda.device_count()):
            raise ConfigError(f'device {name}: this machine has {torch.cuda.device_count()} '
                              'CUDA device(s)')
    return torch.device(name)
