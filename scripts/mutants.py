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

import fnmatch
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
#: test files every scope needs besides test/*.py not named test_* (conftest.py, the
#: *_support.py helpers: every scope gets those)
SUPPORT = ('conftest.py', 'test_map_helpers.py', 'node_support.py', 'script_support.py',
           'depth_support.py', 'train_eval_data.py')


@dataclass(frozen=True)
class Scope:
    """Modules to mutate and the test files that should kill their mutants."""

    name: str
    modules: tuple[str, ...]
    tests: tuple[str, ...]
    #: functions whose mutants run, as mutmut names them: `<module>.x_<function>` or
    #: `<module>.xǁ<Class>ǁ<method>` (fnmatch globs, `*` appended); empty: every function.
    #: A scope names the functions whose failure a user cannot see, so a run fits its cap.
    functions: tuple[str, ...] = ()
    #: pytest -k expression of the scope's tests to leave out (too slow to run per mutant)
    keep: str = ''

    def patterns(self) -> list[str]:
        """Name globs for mutmut: each matches a function's mangled name and its mutants."""
        return [f'{name}*' for name in self.functions]

    def selected(self, mutant: str) -> bool:
        """Whether a mutant (`<mangled function>__mutmut_<n>`) belongs to this scope's run."""
        return not self.functions or any(fnmatch.fnmatch(mutant, p) for p in self.patterns())


def functions(module: str, *names: str) -> tuple[str, ...]:
    """The mangled names mutmut gives `names` in `module` ('Class.method' for a method)."""
    dotted = module.removesuffix('.py').replace('/', '.')
    out = []
    for name in names:
        cls, _, fn = name.rpartition('.')
        out.append(f'{dotted}.x\u01c1{cls}\u01c1{fn}' if cls else f'{dotted}.x_{fn}')
    return tuple(out)


SCOPES = (
    # test_map_durability (kill -9 writers in child processes, tens of seconds a run) is left
    # out to keep the scope within its time cap; test_map_pragmas covers the durability settings.
    # Durability settings, the schema / dim refusal, deletes and reads over several 500-id
    # statements, and what `map verify` reports; insert and the connection set-up reach every
    # test (minutes a mutant) and show in every other test's failure, so they are left out.
    Scope('store', ('dad_ros/mapping/store.py',),
          ('test_map_store.py', 'test_map_pragmas.py', 'test_map_attachments.py',
           'test_map_open.py', 'test_map_integrity.py'),
          functions('dad_ros/mapping/store.py', 'check_sqlite_file', 'KeyframeStore._check_meta',
                    'KeyframeStore._migrate', 'KeyframeStore.delete',
                    'KeyframeStore.checkpoint', 'KeyframeStore.durability',
                    'KeyframeStore.next_id', 'KeyframeStore.vectors',
                    'KeyframeStore._ids_with_vectors', 'KeyframeStore._decode',
                    'KeyframeStore.iter_vectors', 'KeyframeStore.attachment',
                    'KeyframeStore._attachment_problems', 'KeyframeStore.integrity_problems',
                    '_blob_problem', '_chunks')),
    # The covariance, its calibration and acceptance: the functions whose error a user cannot
    # see (a pose graph trusting a covariance a few times too small). Matching and PnP
    # RANSAC themselves show in the accept / reject tests and are left out of the run.
    Scope('verify', ('dad_ros/verify/estimate.py',),
          ('test_verify_estimate.py', 'test_verify_edge.py', 'test_verify_covariance.py'),
          functions('dad_ros/verify/estimate.py', 'calibrated_covariance', 'estimator',
                    'accept', 'choose', 'reversed_estimate', '_point_covariance',
                    '_covariance_from_information', '_PnPModel.covariance',
                    'Verification.in_base', 'Verification.to_edge'),
          # rendered pairs (test_verify_estimate) and the 150-pair NEES runs (test_verify_noise,
          # a minute a mutant here) are left out: the kill rate is without them
          keep='not rendered'),
    # Calibration of the covariance factor and the NEES statistics it rests on, on the
    # synthetic records of test_verify_covariance (a second a mutant); the rendered pairs of
    # test_verify_calibration (half a minute a mutant) are left out of the run.
    Scope('calibration', ('dad_ros/sim/evaluate.py', 'dad_ros/sim/calibration.py'),
          ('test_verify_covariance.py',),
          functions('dad_ros/sim/evaluate.py', 'nees', 'calibrate_inflation',
                    'nees_tolerance', 'chi2_6_cdf', 'chi2_6_quantile')
          + functions('dad_ros/sim/calibration.py', 'nees_values', '_usable',
                      'calibrate_tail')),
    Scope('losses', ('dad_ros/train/losses.py',), ('test_train_losses.py',)),
    Scope('pairs', ('dad_ros/train/pairs.py',), ('test_train_pairs.py',)),
    # The store's write path and connection set-up (WAL, synchronous, busy timeout, create,
    # insert in one transaction, the corrupt-database error): the store scope leaves them out.
    Scope('storewrite', ('dad_ros/mapping/store.py',),
          ('test_map_store.py', 'test_map_pragmas.py', 'test_map_attachments.py',
           'test_map_open.py', 'test_map_integrity.py', 'test_map_store_writes.py'),
          functions('dad_ros/mapping/store.py', 'KeyframeStore.__init__',
                    'KeyframeStore.corrupt', 'KeyframeStore._transaction',
                    'KeyframeStore._execute_script', 'KeyframeStore._create',
                    'KeyframeStore.close', 'KeyframeStore.new_session', 'KeyframeStore.insert',
                    '_rowid', '_pid')),
    # Planning of the verification pairs: spec round trip, true / far / alias geometry, looks
    # (not the pixel renderer, whose tests take seconds a pair).
    Scope('simpairs', ('dad_ros/sim/pairs.py',), ('test_sim_pairs_plan.py',),
          functions('dad_ros/sim/pairs.py', 'PairSpec.is_true', 'PairSpec.same_look',
                    'PairSpec.truth', 'PairSpec.distance', 'PairSpec.yaw_difference_deg',
                    'PairSpec.as_dict', 'PairSpec.from_dict', '_field', '_str', '_int',
                    '_place', 'camera_pose', '_style', '_forest', '_clear', '_near_path',
                    '_keyframe_pose', '_wrap', '_looks', '_true_query', '_far_query',
                    '_alias_query', 'plan_pairs', 'plan_set')),
    Scope('wildcross', ('dad_ros/eval/retrieval/wildcross.py',), ('test_eval_wildcross.py',)),
    Scope('poses', ('dad_ros/data/poses.py',), ('test_data_poses.py',)),
    Scope('sync', ('dad_ros/data/sync.py',), ('test_data_sync.py',)),
    # Which backend and number format run: a wrong choice is silent (slower, or fp32 where
    # bf16 was meant). The choice is pure functions of flags and load, so the tests that build
    # a model, train a step or convert to OpenVINO (seconds each, a minute a mutant on shared
    # cores) are left out of the run; they test what runs once the choice is made.
    Scope('precision', ('dad_ros/model/policy.py', 'dad_ros/model/precision.py',
                        'dad_ros/model/runtime.py', 'dad_ros/train/precision.py'),
          ('test_model_policy.py', 'test_train_precision.py', 'test_model_runtime.py',
           'test_model_precision_choice.py'),
          functions('dad_ros/model/policy.py', 'cpu_kind', 'cpu_busy', 'openvino_allowed',
                    'load_per_core', 'auto_cpu_plan')
          + functions('dad_ros/model/precision.py', 'cpu_flags', '_torch_cpu_flags',
                      'cpu_fast_dtype', 'cuda_fast_dtype', 'resolve_precision', 'dtype_name')
          + functions('dad_ros/model/runtime.py', 'resolve_backend', '_onnxruntime_backend',
                      'onnx_precision', 'resolve_runtime')
          + functions('dad_ros/train/precision.py', 'resolve_step_precision', 'to_storage',
                      'from_storage', 'StepPrecision.dtype', 'StepPrecision.autocast',
                      'StepPrecision.storage_dtype'),
          keep='not (encoder or bit_exact or bf16_torch or autocast_runs or student '
               'or agrees or measured_bound or cache_key or never_reuses or damaged_cache '
               'or execution_graph or compiled_fp32 or one_stream or bf16_step or fp32_runs '
               'or storage_halves or resume_refuses or loss_scaled)'),
    # The conventions a pose graph silently depends on (edge direction, covariance order,
    # robust kernels, drift, alignment); the CLI's tables and plots are left out of the run.
    Scope('posegraph', ('dad_ros/eval/loops/posegraph.py',),
          ('test_eval_posegraph.py', 'test_eval_posegraph_units.py'),
          functions('dad_ros/eval/loops/posegraph.py', 'reverse_measurement',
                    'Odometry.integrate', 'true_increments', 'simulate_odometry',
                    'edge_factors', 'check_covariance', 'nominal_covariance',
                    'candidate_factors', 'kernel_weight', '_pose3', 'loop_noise',
                    'loop_factor', 'optimise', '_log_gtsam', 'align_se3',
                    'trajectory_error'),
          # the CLI test that draws the plots (18 s a run) is left out; the others optimise too
          keep='not cli_writes_tables_curves_and_plots'),
)


def _option(name: str, values: Sequence[str]) -> str:
    """A setup.cfg list option, one value a line (mutmut splits on newlines)."""
    return f'{name} =\n' + ''.join(f'    {v}\n' for v in values)


def _config(modules: Sequence[str], tests: Sequence[str], keep: str = '') -> str:
    """The [mutmut] section of setup.cfg for one scope."""
    args = ['-q', '-p', 'no:cacheprovider'] + (['-k', keep] if keep else [])
    return ('[mutmut]\nsource_paths = dad_ros\nprocess_isolation = forkserver\n'
            + _option('only_mutate', modules)
            + _option('pytest_add_cli_args_test_selection', tests)
            + _option('pytest_add_cli_args', args))


def _prepare(scope: Scope) -> Path:
    """A scratch tree with the package, the helpers and the scope's tests, plus its config."""
    work = WORK / scope.name
    shutil.rmtree(work, ignore_errors=True)
    (work / 'test').mkdir(parents=True)
    shutil.copytree(ROOT / 'dad_ros', work / 'dad_ros',
                    ignore=shutil.ignore_patterns('__pycache__'))
    if (ROOT / 'test' / 'data').exists():
        shutil.copytree(ROOT / 'test' / 'data', work / 'test' / 'data')
    helpers = [p.name for p in (ROOT / 'test').glob('*.py') if not p.name.startswith('test_')]
    for name in (*helpers, *SUPPORT, *scope.tests):
        if (ROOT / 'test' / name).exists():
            shutil.copy2(ROOT / 'test' / name, work / 'test' / name)
    tests = [f'test/{t}' for t in scope.tests if (ROOT / 'test' / t).exists()]
    (work / 'setup.cfg').write_text(_config(scope.modules, tests, scope.keep))
    return work


def _outcomes(work: Path, scope: Scope) -> dict[str, str]:
    """Mutant -> outcome (killed, survived, timeout, ...) of the scope's selected functions."""
    out = subprocess.run([sys.executable, '-m', 'mutmut', 'results', '--all', 'true'],
                         cwd=work, capture_output=True, text=True, check=False).stdout
    found = {}
    for line in out.splitlines():
        match = re.match(r'\s*(\S+):\s*(\w[\w ]*)$', line)
        if match and scope.selected(match.group(1)):
            found[match.group(1)] = match.group(2).strip()
    return found


def run_scope(scope: Scope, timeout: int) -> dict[str, object]:
    """Run mutmut on one scope (one worker); its counts and surviving mutant names."""
    work = WORK / scope.name
    if not (os.environ.get('MUTANTS_RESUME') and (work / 'mutants').exists()):
        work = _prepare(scope)  # else mutmut carries on with the mutants not checked yet
    env = {**os.environ, 'OMP_NUM_THREADS': '1', 'HYPOTHESIS_PROFILE': 'ci'}
    rc: int | None = None
    try:
        rc = subprocess.run([sys.executable, '-m', 'mutmut', 'run', '--max-children', '1',
                             *scope.patterns()],
                            cwd=work, env=env, timeout=timeout, check=False,
                            stdout=subprocess.DEVNULL).returncode
    except subprocess.TimeoutExpired:
        pass  # capped: the results so far still count (MUTANTS_RESUME=1 goes on)
    outcomes = _outcomes(work, scope)
    counts = Counter(outcomes.values())
    killed = counts.get('killed', 0) + counts.get('timeout', 0)
    tried = killed + counts.get('survived', 0)
    return {'scope': scope.name, 'modules': list(scope.modules),
            'functions': list(scope.functions), 'finished': rc == 0, 'mutmut_rc': rc,
            'counts': dict(counts), 'kill_rate': round(killed / tried, 3) if tried else None,
            'survivors': sorted(m for m, what in outcomes.items() if what == 'survived')}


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
