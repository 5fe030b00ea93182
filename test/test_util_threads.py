"""Thread policy: OpenMP wait policy and thread count set before torch starts its pool."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
import torch

from dad_ros.util.threads import WAIT_POLICY, apply_thread_policy, available_cores

PROBE = '''
import json, os, sys
from dad_ros.util.threads import apply_thread_policy
assert 'torch' not in sys.modules  # the policy module imports nothing heavy
policy = apply_thread_policy(int(sys.argv[1]))
import torch
print(json.dumps({'wait': os.environ.get('OMP_WAIT_POLICY'), 'threads': torch.get_num_threads(),
                  'policy_threads': policy.threads, 'before': policy.applied_before_torch,
                  'reason': policy.reason}))
'''


def probe(threads: int, **env: str) -> dict:
    clean = {k: v for k, v in os.environ.items()
             if k not in ('OMP_NUM_THREADS', 'OMP_WAIT_POLICY')}
    out = subprocess.run([sys.executable, '-c', PROBE, str(threads)], env={**clean, **env},
                         capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_policy_before_torch_sets_passive_wait_and_the_thread_count() -> None:
    got = probe(1)
    assert got['wait'] == WAIT_POLICY == 'PASSIVE'
    assert got['threads'] == got['policy_threads'] == 1
    assert got['before'] is True


@pytest.mark.slow  # two fresh interpreters importing torch
def test_policy_default_uses_every_core_and_respects_the_environment() -> None:
    got = probe(0)
    # OMP_NUM_THREADS stays unset, so torch picks its own default (its physical cores).
    assert got['policy_threads'] == available_cores()
    assert 1 <= got['threads'] <= available_cores()
    got = probe(0, OMP_WAIT_POLICY='ACTIVE', OMP_NUM_THREADS='1')
    assert got['wait'] == 'ACTIVE' and got['threads'] == 1
    assert 'from the environment' in got['reason'] and 'from OMP_NUM_THREADS' in got['reason']


def test_policy_after_torch_still_sets_the_thread_count() -> None:
    env: dict[str, str] = {}
    before = torch.get_num_threads()
    try:
        policy = apply_thread_policy(1, environ=env)
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)
    assert policy.applied_before_torch is False and 'already imported' in policy.reason
    assert env == {'OMP_WAIT_POLICY': 'PASSIVE'}
    with pytest.raises(ValueError, match='>= 0'):
        apply_thread_policy(-1, environ={})


def test_cli_applies_the_policy_with_the_threads_flag(monkeypatch, tmp_path) -> None:
    from dad_ros import cli

    seen: list[int] = []
    monkeypatch.setattr(cli, 'apply_thread_policy', seen.append)
    code = cli.main(['embed', '--checkpoint', str(tmp_path / 'none.ckpt'), '--threads', '1',
                     '--out', str(tmp_path / 'o.npy'), str(tmp_path / 'none.png')])
    assert code == 2 and seen == [1]
