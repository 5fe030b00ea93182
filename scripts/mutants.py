#!/usr/bin/env python3
"""Mutation testing (`make mutants`): one mutmut run per scope, kill rates per module.

Each scope names the modules whose failure a user cannot see and the test files that guard
them. A scope runs in its own scratch copy under build/mutants/<scope>/ (dad_ros/, the shared
test helpers and only that scope's test files), so mutmut's one stats pass runs those tests,
not the whole suite. One worker, a wall-clock cap per scope: a bench run, not part of
`make test`.

    python scripts/mutants.py                 # every scope
    python scripts/mutants.py poses losses    # some scopes
    MUTANTS_TIMEOUT=900 python scripts/mutants.py store
    MUTANTS_RESUME=1 python scripts/mutants.py losses   # go on where a capped run stopped
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
WORK = ROOT / 'build' / 'mutants'
#: test files every scope needs (fixtures and helpers the test files import)
SUPPORT = ('conftest.py', 'test_map_helpers.py', 'node_support.py', 'script_support.py',
           'depth_support.py', 'train_eval_data.py')


@dataclass(frozen=True)
class Scope:
    """Modules to mutate and the test files that should kill their mutants."""

    name: str
    modules: tuple[str, ...]
    tests: tuple[str, ...]


SCOPES = (
    # test_map_durability (kill -9 writers in child processes, tens of seconds a run) is left
    # out to keep the scope within its time cap; test_map_pragmas covers the durability settings.
    Scope('store', ('dad_ros/mapping/store.py',),
          ('test_map_store.py', 'test_map_pragmas.py', 'test_map_attachments.py',
           'test_map_open.py')),
    Scope('verify', ('dad_ros/verify/estimate.py',),
          ('test_verify_estimate.py', 'test_verify_noise.py', 'test_verify_edge.py')),
    Scope('calibration', ('dad_ros/sim/evaluate.py',),
          ('test_verify_calibration.py', 'test_verify_noise.py')),
    Scope('losses', ('dad_ros/train/losses.py',), ('test_train_losses.py',)),
    Scope('pairs', ('dad_ros/train/pairs.py',), ('test_train_pairs.py',)),
    Scope('wildcross', ('dad_ros/eval/retrieval/wildcross.py',), ('test_eval_wildcross.py',)),
    Scope('poses', ('dad_ros/data/poses.py',), ('test_data_poses.py',)),
    Scope('sync', ('dad_ros/data/sync.py',), ('test_data_sync.py',)),
    Scope('precision', ('dad_ros/model/precision.py', 'dad_ros/train/precision.py'),
          ('test_train_precision.py', 'test_model_runtime.py')),
    Scope('posegraph', ('dad_ros/eval/loops/posegraph.py',), ('test_eval_posegraph.py',)),
)


def _option(name: str, values: Sequence[str]) -> str:
    """A setup.cfg list option, one value a line (mutmut splits on newlines)."""
    return f'{name} =\n' + ''.join(f'    {v}\n' for v in values)


def _config(modules: Sequence[str], tests: Sequence[str]) -> str:
    """The [mutmut] section of setup.cfg for one scope."""
    return ('[mutmut]\nsource_paths = dad_ros\nprocess_isolation = forkserver\n'
            + _option('only_mutate', modules)
            + _option('pytest_add_cli_args_test_selection', tests)
            + _option('pytest_add_cli_args', ['-q', '-p', 'no:cacheprovider']))


def _prepare(scope: Scope) -> Path:
    """A scratch tree with the package, the helpers and the scope's tests, plus its config."""
    work = WORK / scope.name
    shutil.rmtree(work, ignore_errors=True)
    (work / 'test').mkdir(parents=True)
    shutil.copytree(ROOT / 'dad_ros', work / 'dad_ros',
                    ignore=shutil.ignore_patterns('__pycache__'))
    if (ROOT / 'test' / 'data').exists():
        shutil.copytree(ROOT / 'test' / 'data', work / 'test' / 'data')
    for name in SUPPORT + scope.tests:
        if (ROOT / 'test' / name).exists():
            shutil.copy2(ROOT / 'test' / name, work / 'test' / name)
    tests = [f'test/{t}' for t in scope.tests if (ROOT / 'test' / t).exists()]
    (work / 'setup.cfg').write_text(_config(scope.modules, tests))
    return work


def _counts(work: Path) -> Counter[str]:
    """Mutant outcomes from `mutmut results --all true` (killed, survived, timeout, ...)."""
    out = subprocess.run([sys.executable, '-m', 'mutmut', 'results', '--all', 'true'],
                         cwd=work, capture_output=True, text=True, check=False).stdout
    counts: Counter[str] = Counter()
    for line in out.splitlines():
        match = re.match(r'\s*\S+:\s*(\w[\w ]*)$', line)
        if match:
            counts[match.group(1).strip()] += 1
    return counts


def _survivors(work: Path) -> list[str]:
    out = subprocess.run([sys.executable, '-m', 'mutmut', 'results'], cwd=work,
                         capture_output=True, text=True, check=False).stdout
    return [line.split(':')[0].strip() for line in out.splitlines()
            if line.strip().endswith('survived')]


def run_scope(scope: Scope, timeout: int) -> dict[str, object]:
    """Run mutmut on one scope (one worker); its counts and surviving mutant names."""
    work = WORK / scope.name
    if not (os.environ.get('MUTANTS_RESUME') and (work / 'mutants').exists()):
        work = _prepare(scope)  # else mutmut carries on with the mutants not checked yet
    env = {**os.environ, 'OMP_NUM_THREADS': '1', 'HYPOTHESIS_PROFILE': 'ci'}
    try:
        subprocess.run([sys.executable, '-m', 'mutmut', 'run', '--max-children', '1'],
                       cwd=work, env=env, timeout=timeout, check=False,
                       stdout=subprocess.DEVNULL)
        finished = True
    except subprocess.TimeoutExpired:
        finished = False
    counts = _counts(work)
    killed = counts.get('killed', 0) + counts.get('timeout', 0)
    tried = killed + counts.get('survived', 0)
    return {'scope': scope.name, 'modules': list(scope.modules), 'finished': finished,
            'counts': dict(counts), 'kill_rate': round(killed / tried, 3) if tried else None,
            'survivors': _survivors(work)}


def main(argv: list[str]) -> int:
    """Run the named scopes (all when none) and print one JSON line per scope."""
    timeout = int(os.environ.get('MUTANTS_TIMEOUT', '600'))
    names = set(argv) or {s.name for s in SCOPES}
    unknown = names - {s.name for s in SCOPES}
    if unknown:
        print(f'unknown scopes: {sorted(unknown)}', file=sys.stderr)
        return 2
    for scope in SCOPES:
        if scope.name in names:
            print(json.dumps(run_scope(scope, timeout)), flush=True)
    return 0


if __name__ == '__main__':
    sys.exit(main(sys.argv[1:]))
