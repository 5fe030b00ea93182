"""CPU thread policy for the encoder, applied before torch starts its OpenMP pool.

A robot's CPU always runs other work beside us (SLAM, drivers). With OpenMP's default
active wait, torch's threads spin at every barrier for the one whose core was taken, and
one busy core out of two made a 2-thread fp32 encode 6.6x slower (docs/model.md). The
passive wait policy lets a waiting thread sleep instead. OpenMP reads it once, when the
library starts, so `apply_thread_policy` must run before the first `import torch`; the CLI
and the node call it first thing. This module imports nothing heavy.
"""

from __future__ import annotations

import os
import sys
from collections.abc import MutableMapping
from dataclasses import dataclass

#: OpenMP wait policy the policy sets unless the environment already names one.
WAIT_POLICY = 'PASSIVE'


@dataclass(frozen=True)
class ThreadPolicy:
    """What `apply_thread_policy` decided (for logs and diagnostics).

    Attributes:
        threads: torch intra-op threads.
        wait_policy: OMP_WAIT_POLICY in force for torch's pool.
        applied_before_torch: False when torch was already imported, so the wait policy
            could not reach its pool (the thread count still was set).
        reason: One line saying where each value came from.

    """

    threads: int
    wait_policy: str
    applied_before_torch: bool
    reason: str


def available_cores() -> int:
    """Cores this process may run on (its affinity mask), at least 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def apply_thread_policy(num_threads: int = 0,
                        environ: MutableMapping[str, str] | None = None) -> ThreadPolicy:
    """Set torch's thread count and OpenMP's wait policy; call before importing torch.

    Args:
        num_threads: torch intra-op threads; 0 = OMP_NUM_THREADS if set, else every
            available core (safe with the passive wait policy, see the module docstring).
            A positive count is passed on through OMP_NUM_THREADS (torch not imported yet)
            or torch.set_num_threads (already imported).
        environ: The environment to edit (default os.environ; tests pass a copy).

    Returns:
        The decision, with a reason line to log.

    Raises:
        ValueError: num_threads is negative.

    """
    if num_threads < 0:
        msg = f'num_threads must be >= 0, got {num_threads}'
        raise ValueError(msg)
    env = os.environ if environ is None else environ
    notes = []
    if env.get('OMP_WAIT_POLICY'):
        wait = env['OMP_WAIT_POLICY']
        notes.append(f'OMP_WAIT_POLICY={wait} from the environment')
    else:
        wait = env['OMP_WAIT_POLICY'] = WAIT_POLICY
        notes.append(f'OMP_WAIT_POLICY={wait}')
    from_env = env.get('OMP_NUM_THREADS', '')
    before = 'torch' not in sys.modules
    if num_threads > 0:
        threads = num_threads
        notes.append(f'{threads} threads as asked')
        if before:
            env['OMP_NUM_THREADS'] = str(threads)
    elif from_env.isdigit() and int(from_env) > 0:
        threads = int(from_env)
        notes.append(f'{threads} threads from OMP_NUM_THREADS')
    else:
        # Left unset on purpose: torchrun and other launchers pick their own default when
        # OMP_NUM_THREADS is absent, and torch's own default is the core count anyway.
        threads = available_cores()
        notes.append(f'{threads} threads = available cores')
    if not before:
        import torch

        torch.set_num_threads(threads)
        notes.append('torch was already imported, so the wait policy may not reach its pool')
    return ThreadPolicy(threads, wait, before, '; '.join(notes))
