"""`make demo`: synthetic forests -> DAD training -> WildCross evaluation -> live loop closures.

The orchestrator only runs the project's own commands (`dad_ros synth|train|eval|play`,
`vpr_node`, `candidate_log`, `diagnostics_log`) as subprocesses, then scores what they wrote
with the package's own scorer (`dad_ros.eval.loops.report`, as `dad_ros posegraph` does). It
imports no ROS package itself.

Run: `.venv/bin/python scripts/demo.py [--out demo_out]`; `--make-base DIR` reproduces the
bundled base model `models/dad_ros_demo_salad.ckpt` instead (see docs/demo.md).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from dad_ros.pipeline.node_config import NodeConfig
from dad_ros.util import atomic_write

ROOT = Path(__file__).resolve().parent.parent
BASE_CKPT = ROOT / 'models' / 'dad_ros_demo_salad.ckpt'


# --------------------------------------------------------------------------- settings


@dataclass(frozen=True)
class ForestSpec:
    """One synthetic forest: its seed, how many traversals, which ones train, validate, test."""

    prefix: str
    seed: int
    traversals: int
    train: tuple[int, ...] = ()
    held_out: tuple[int, ...] = ()
    val: int = 0  # the traversal whose R@1 picks the learning rates (0: none); never evaluated

    def name(self, index: int) -> str:
        """Bag name of traversal `index` (1-based, as `dad_ros synth` names them)."""
        return f'{self.prefix}-{index:02d}'


@dataclass(frozen=True)
class Settings:
    """Everything the demo decides: WildCross's protocol scaled down to a 600 m synthetic loop.

    WildCross: 25 m true positives, 5 m / 10 deg training positives, 50 m negatives, 600 s
    intra-sequence window, every 5th frame of sequences several km long. Here: a 600 m loop
    (about 190 m across), 2 m between frames, a 778 m drive per traversal (so the last 178 m
    revisit the start), the same 25 / 5 / 10 / 50 thresholds, a 100 s window (200 m of driving)
    and every frame.
    """

    size: str = '320x240'
    detail: float = 1.0  # SIFT texture for the replay's verified loops (docs/demo.md)
    fps: float = 1.0
    speed: float = 2.0
    frames: int = 390
    path_length: float = 600.0
    image_size: int = 126
    forest_a: ForestSpec = ForestSpec('A', 1, 8, train=(1, 2, 3, 5, 7), held_out=(4, 6), val=8)
    forest_b: ForestSpec = ForestSpec('B', 2, 3, held_out=(1, 3))
    replay: str = 'B-01'
    threshold_m: float = 25.0
    time_window_s: float = 100.0
    stride: int = 1
    dad_epochs: int = 5
    finetune_epochs: int = 5
    dad_lr: float = 1e-3  # F_d and alpha; both lrs picked on forest A's val traversal
    finetune_lr: float = 3e-5
    augment: float = 0.5  # photometric augmentation of both runs' RGB (dad_ros train --augment)
    exclude_adjacent_s: float = 30.0  # positives come from other traversals
    anchor_every: int = 2
    train_seed: int = 0
    rate: float = 10.0
    exclude_recent_s: float = 60.0
    min_score: float = 0.0  # 0: calibrated on a training traversal of forest A (see calibrate)
    # the calibrated min_score keeps this fraction of the correct best matches there (None: best
    # F1): the node verifies, so verification, not the threshold, supplies the precision
    keep_correct: float | None = 1.0
    top_k: int = NodeConfig.top_k
    extra: dict[str, Any] = field(default_factory=dict)

    def synth_args(self, forest: ForestSpec, out: Path) -> list[str]:
        """`dad_ros synth` arguments that write `forest` into `out`."""
        return ['synth', '--out', str(out), '--seed', str(forest.seed), '--traversals',
                str(forest.traversals), '--frames', str(self.frames), '--size', self.size,
                '--fps', str(self.fps), '--speed', str(self.speed), '--path-length',
                str(self.path_length), '--detail', f'{self.detail:g}', '--prefix',
                forest.prefix]


#: `--quick`: the same pipeline on less data, to check it runs (its numbers mean nothing).
QUICK = Settings(frames=200, path_length=300.0, dad_epochs=1, finetune_epochs=1)


def train_args(s: Settings, data: Path, base: Path, mode: str, out: Path,
               threads: int) -> list[str]:
    """`dad_ros train` arguments for DAD or the RGB fine-tuned baseline on forest A.

    fp32 explicitly (the recorded figures are fp32 runs); both runs share one frame cache
    beside their run directories, so each bag is decoded once for the two. Both validate on
    forest A's `val` traversal, which is neither trained on nor evaluated, and get the same
    augmentation.
    """
    fa = s.forest_a
    bags = [str(data / fa.name(i)) for i in fa.train]
    epochs, lr = (s.dad_epochs, s.dad_lr) if mode == 'dad' else (s.finetune_epochs,
                                                                  s.finetune_lr)
    return ['train', '--bag', *bags, '--val-bag', str(data / fa.name(fa.val)),
            '--base', str(base), '--mode', mode, '--image-size', str(s.image_size),
            '--epochs', str(epochs), '--lr', f'{lr:g}', '--augment', f'{s.augment:g}',
            '--exclude-adjacent-s',
            str(s.exclude_adjacent_s), '--anchor-every', str(s.anchor_every),
            '--seed', str(s.train_seed), '--device', 'cpu', '--precision', 'fp32',
            '--threads', str(threads), '--val-threshold', str(s.threshold_m),
            '--cache-dir', str(out.parent / 'cache'), '--out', str(out), '--no-progress']


def eval_args(s: Settings, data_a: Path, data_b: Path, base: Path, dad: Path, ft: Path,
              out: Path) -> list[str]:
    """`dad_ros eval` arguments: three models on the held-out traversals of A and of B.

    fp32 torch explicitly: the demo's recorded figures are the fp32 reference numbers.
    """
    bags = [str(data_a / s.forest_a.name(i)) for i in s.forest_a.held_out]
    bags += [str(data_b / s.forest_b.name(i)) for i in s.forest_b.held_out]
    return ['eval', '--bag', *bags, '--base', str(base), '--dad', str(dad), '--rgb-finetuned',
            str(ft), '--protocol', 'both', '--stride', str(s.stride), '--time-window',
            str(s.time_window_s), '--threshold', str(s.threshold_m), '--image-size',
            str(s.image_size), '--device', 'cpu', '--precision', 'fp32', '--backend', 'torch',
            '--out', str(out)]


def node_params(s: Settings, base: Path, dad: Path, map_dir: Path, min_score: float) -> dict:
    """vpr_node parameters for the replay; everything else keeps its `NodeConfig` default.

    Verification is on (the DAD student reads depth_topic, so `auto` would verify too; `on`
    says it): each keyframe's candidates are checked with SIFT + PnP against the features
    stored with the map keyframe, using the CameraInfo the bag carries, and `~/loop_closure`
    and `~/loop_closure_edges` carry verified loops only. `exclude_recent_s` is the demo's
    revisit window (60 s = 120 m of driving, twice the node's default), so a loop is a return
    to a place, not the last stretch of road. `buffer_size` holds the whole traversal: the
    replay plays faster than a verifying node keeps up on two shared cores, and every frame
    should become a keyframe (the robot's default, latest-wins, would drop them instead).
    """
    return {'base_checkpoint': str(base), 'dad_checkpoint': str(dad), 'map_path': str(map_dir),
            'device': 'cpu', 'num_threads': 1, 'image_size': s.image_size,
            'precision': 'fp32',  # min_score is calibrated on fp32 embeddings (calibrate)
            'min_score': float(min_score), 'top_k': s.top_k,
            'exclude_recent_s': s.exclude_recent_s, 'verify': 'on', 'buffer_size': s.frames,
            # the synthetic bag's topics (the node's defaults are relative, for remapping)
            'rgb_topic': '/camera/color/image_raw', 'depth_topic': '/camera/depth/image_raw',
            'odom_topic': '/odom'}


def play_args(s: Settings, bag: Path, config: NodeConfig) -> list[str]:
    """`dad_ros play` arguments that replay `bag` to a node configured by `config`.

    Exactly the topics the node reads (RGB, depth, odometry and the CameraInfo a verifying
    node needs for its intrinsics): `--wait-subscribers` waits for each, and would wait its full
    time for a topic nobody subscribes to.
    """
    topics = [config.rgb_topic, config.depth_topic, config.odom_topic]
    if config.verifies:
        topics.append(config.camera_info)
    return ['play', '--bag', str(bag), '--rate', f'{s.rate:g}', '--wait-subscribers', '20',
            '--delay', '1', '--topics', *[t for t in topics if t]]


# --------------------------------------------------------------------------- tables


def _pct(value: float) -> str:
    return 'n/a' if value is None or (isinstance(value, float) and math.isnan(value)) \
        else f'{100 * value:.1f}%'


def markdown_table(header: Sequence[str], rows: Iterable[Sequence[str]]) -> str:
    """A GitHub-flavoured Markdown table."""
    lines = ['| ' + ' | '.join(header) + ' |', '|' + ' --- |' * len(header)]
    lines += ['| ' + ' | '.join(str(c) for c in row) + ' |' for row in rows]
    return '\n'.join(lines)


# --------------------------------------------------------------------------- running


class Runner:
    """Runs the demo's child processes with logs, timings and one environment."""

    def __init__(self, out: Path, domain_id: int, threads: int = 2) -> None:
        self.out = out
        self.logs = out / 'logs'
        self.logs.mkdir(parents=True, exist_ok=True)
        self.timings: dict[str, float] = {}
        self.env = dict(os.environ)
        self.env.pop('ROS_LOCALHOST_ONLY', None)
        self.env.update(ROS_DOMAIN_ID=str(domain_id), ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST',
                        OMP_NUM_THREADS=str(threads), PYTHONUNBUFFERED='1',
                        RCUTILS_COLORIZED_OUTPUT='0')

    def dad_ros(self, args: Sequence[str]) -> list[str]:
        """Build the argv that runs the dad_ros CLI with this interpreter."""
        return [sys.executable, '-m', 'dad_ros.cli', *args]

    def run(self, name: str, argv: Sequence[str], quiet: bool = False,
            env: Mapping[str, str] | None = None) -> None:
        """Run one command to completion; its output is shown (or logged when quiet)."""
        print(f'$ {" ".join(_short(a) for a in argv)}', flush=True)
        t0 = time.perf_counter()
        log = self.logs / f'{name}.log'
        with log.open('w') as fh:
            stdout = fh if quiet else None
            result = subprocess.run(list(argv), env=dict(env or self.env), cwd=ROOT,
                                    stdout=stdout,
                                    stderr=subprocess.STDOUT if quiet else None, check=False)
        self.timings[name] = time.perf_counter() - t0
        if result.returncode != 0:
            hint = f' (log: {log})' if quiet else ''
            raise SystemExit(f'demo: step {name!r} failed with exit code '
                             f'{result.returncode}{hint}')

    def parallel(self, jobs: Mapping[str, Sequence[str]], progress: Any = None) -> None:
        """Run commands side by side (logged); `progress()` is polled while they run."""
        t0 = time.perf_counter()
        procs = {}
        for name, argv in jobs.items():
            print(f'$ {" ".join(_short(a) for a in argv)}  > {self.logs / (name + ".log")}',
                  flush=True)
            fh = (self.logs / f'{name}.log').open('w')
            procs[name] = (subprocess.Popen(list(argv), env=self.env, cwd=ROOT, stdout=fh,
                                            stderr=subprocess.STDOUT), fh)
        try:
            while any(p.poll() is None for p, _ in procs.values()):
                if progress is not None:
                    progress()
                time.sleep(1.0)
            if progress is not None:
                progress()
        finally:
            for p, fh in procs.values():
                if p.poll() is None:
                    p.terminate()
                    p.wait(timeout=30)
                fh.close()
        for name, (p, _) in procs.items():
            self.timings[name] = time.perf_counter() - t0
            if p.returncode != 0:
                tail = (self.logs / f'{name}.log').read_text(errors='replace')[-2000:]
                raise SystemExit(f'demo: step {name!r} failed with exit code {p.returncode}; '
                                 f'end of {self.logs / (name + ".log")}:\n{tail}')


def _short(arg: str) -> str:
    """Arguments as printed: paths relative to the repository when inside it."""
    try:
        return str(Path(arg).resolve().relative_to(ROOT)) if arg.startswith('/') else arg
    except ValueError:
        return arg


def _epochs_done(run_dirs: Sequence[Path]) -> int:
    done = 0
    for d in run_dirs:
        log = d / 'log.jsonl'
        if log.is_file():
            for line in log.read_text().splitlines():
                if '"type": "epoch"' in line and '"epoch": 0,' not in line:
                    done += 1
    return done


def _stage(title: str) -> None:
    print(f'\n=== {title}', flush=True)


# --------------------------------------------------------------------------- stages


def synthesize(runner: Runner, s: Settings) -> tuple[Path, Path]:
    """Forest A (training + held-out traversals) and forest B (held out), side by side."""
    data_a, data_b = runner.out / 'data' / 'forest_a', runner.out / 'data' / 'forest_b'
    jobs = {}
    for forest, path in ((s.forest_a, data_a), (s.forest_b, data_b)):
        if (path / 'synth.json').is_file():
            print(f'reusing {_short(str(path))} (delete it to regenerate)')
            continue
        shutil.rmtree(path, ignore_errors=True)
        jobs[f'synth_{forest.prefix}'] = runner.dad_ros(s.synth_args(forest, path))
    if jobs:
        runner.parallel(jobs)
    return data_a, data_b


def train(runner: Runner, s: Settings, data_a: Path, base: Path) -> tuple[Path, Path]:
    """DAD and the RGB fine-tuned baseline, one CPU thread each, side by side."""
    from tqdm import tqdm

    runs = runner.out / 'runs'
    dad_dir, ft_dir = runs / 'dad', runs / 'rgb_finetune'
    for d in (dad_dir, ft_dir, runs / 'cache'):  # the shared frame cache of the two runs
        shutil.rmtree(d, ignore_errors=True)
    jobs = {'train_dad': runner.dad_ros(train_args(s, data_a, base, 'dad', dad_dir, 1)),
            'train_rgb_finetune': runner.dad_ros(
                train_args(s, data_a, base, 'rgb-finetune', ft_dir, 1))}
    bars: list[Any] = []

    def progress() -> None:
        if not bars:  # after the commands are printed
            bars.append(tqdm(total=s.dad_epochs + s.finetune_epochs,
                             desc='training epochs (both runs)', unit='epoch'))
        bars[0].n = _epochs_done([dad_dir, ft_dir])
        bars[0].refresh()

    try:
        runner.parallel(jobs, progress)
    finally:
        for bar in bars:
            bar.close()
    return best_checkpoint(dad_dir / 'dad.pt'), best_checkpoint(ft_dir / 'rgb_finetuned.pt')


def best_checkpoint(last: Path) -> Path:
    """The best-validation copy beside a run's last checkpoint (A-08 picks the epoch).

    The last epoch is what training happened to end on; the epoch with the best R@1 on the
    validation traversal is the recipe's choice, made without looking at evaluated data.
    """
    best = last.with_name(f'{last.stem}_best{last.suffix}')
    if not best.is_file():
        raise SystemExit(f'demo: {best} missing: training wrote no best-validation checkpoint '
                         '(was --val-bag given?)')
    return best


def calibrate(s: Settings, data_a: Path, base: Path, dad: Path) -> tuple[float, dict]:
    """Pick the node's min_score on training traversal A-01 (never on the replayed forest).

    Embeds every frame with the DAD student; `dad_ros.eval.loops.scoring.calibrate_min_score` takes
    each frame's best match among frames at least `exclude_recent_s` older and keeps the
    highest threshold that accepts `keep_correct` of the correct ones (correct = within
    `threshold_m`), or with `keep_correct` None the one with the best F1. The node verifies its
    candidates, so a threshold that trades recall for precision only hides revisits from
    verification: at the best-F1 threshold 12 of the 27 revisits the replay missed had no
    candidate at all (docs/demo.md, "Live loop closures, verified").
    """
    import numpy as np
    import torch

    from dad_ros.data import open_frames
    from dad_ros.eval.loops.scoring import calibrate_min_score
    from dad_ros.eval.loops.settings import ScoringConfig
    from dad_ros.model import load_dad, load_salad, preprocessor_from_config

    torch.set_num_threads(2)
    model = load_salad(str(base))
    pre = preprocessor_from_config(load_dad(model, str(dad)))
    traversal = s.forest_a.name(s.forest_a.train[0])
    frames = list(open_frames(data_a / traversal))
    xyz = []
    for f in frames:
        if f.pose is None:
            raise SystemExit(f'demo: {traversal} frame {f.stamp:.3f} has no ground-truth pose')
        xyz.append(f.pose.position)
    z = []
    with torch.inference_mode():
        for i in range(0, len(frames), 64):
            chunk = frames[i:i + 64]
            rgb, depth = pre.batch([f.rgb for f in chunk], [f.depth for f in chunk])
            z.append(model.student(rgb, depth).numpy())
    cal = calibrate_min_score(np.concatenate(z), [f.stamp for f in frames], np.array(xyz),
                              ScoringConfig(radius_m=s.threshold_m,
                                            exclude_recent_s=s.exclude_recent_s),
                              keep_correct=s.keep_correct)
    rule = 'best F1' if s.keep_correct is None else \
        f'keeps {100 * s.keep_correct:g}% of the correct best matches'
    return cal.min_score, {'traversal': traversal, 'rule': rule, **cal.as_dict()}


def replay(runner: Runner, s: Settings, data_b: Path, base: Path, dad: Path,
           min_score: float) -> dict[str, Any]:
    """Start vpr_node + listeners, play a held-out traversal, stop with SIGINT, collect.

    `candidate_log` records `~/candidates`, `~/loop_closure` and `~/loop_closure_edges`;
    `diagnostics_log` keeps the node's latest /diagnostics (the demo waits on it until the
    node has worked through its buffer).
    """
    from dad_ros.params import params_yaml

    node_dir = runner.out / 'node'
    shutil.rmtree(node_dir, ignore_errors=True)
    node_dir.mkdir(parents=True)
    values = node_params(s, base, dad, node_dir / 'map', min_score)
    params = node_dir / 'params.yaml'
    atomic_write(params, params_yaml(values))  # checked by NodeConfig before the node starts
    config = NodeConfig.from_mapping(values)
    node_log = node_dir / 'vpr_node.log'
    env = replay_env(dict(runner.env, OMP_NUM_THREADS='1'))
    children: list[tuple[str, subprocess.Popen, Any]] = []

    def spawn(name: str, argv: list[str], log: Path) -> subprocess.Popen:
        print(f'$ {" ".join(_short(a) for a in argv)}  > {_short(str(log))}', flush=True)
        fh = log.open('w')
        proc = subprocess.Popen(argv, env=env, cwd=ROOT, stdout=fh, stderr=subprocess.STDOUT)
        children.append((name, proc, fh))
        return proc

    t0 = time.perf_counter()
    bag = data_b / s.replay
    diagnostics = node_dir / 'diagnostics.json'
    try:
        node = spawn('vpr_node', [sys.executable, '-m', 'dad_ros.ros.vpr_node', '--ros-args',
                                  '--params-file', str(params)], node_log)
        wait_for_line(node, node_log, 'ready:', 120.0)
        spawn('candidate_log', [sys.executable, '-m', 'dad_ros.ros.candidate_log', '--out',
                                str(node_dir / 'candidates.jsonl')],
              node_dir / 'candidate_log.log')
        spawn('diagnostics_log', [sys.executable, '-m', 'dad_ros.ros.diagnostics_log',
                                  '--out', str(diagnostics)], node_dir / 'diagnostics_log.log')
        time.sleep(2.0)  # discovery of the listeners before the first candidate
        runner.run('play', runner.dad_ros(play_args(s, bag, config)), env=env)
        _settle(diagnostics, node, s.frames * 2.0)
    finally:
        stop_children(children)
    runner.timings['node_replay'] = time.perf_counter() - t0
    codes = {name: proc.returncode for name, proc, _ in children}
    if codes.get('vpr_node') != 0:
        raise SystemExit(f'demo: vpr_node exited with {codes.get("vpr_node")}; see {node_log}')
    return {'node_dir': node_dir, 'bag': bag, 'exit_codes': codes, 'params': params}


#: The Fast DDS profile shipped for large images (16 MiB shared-memory segment; docs/node.md,
#: "Performance and DDS"). Fast DDS's default segment, 512 kB, is smaller than one RGB-D pair
#: at 320x240 (230 kB RGB + 307 kB 32FC1 depth): while the node was busy verifying, the
#: player's segment filled and 97 of 390 best-effort pairs were lost at --rate 10; with the
#: profile 390 of 390 arrived.
DDS_PROFILE = ROOT / 'params' / 'fastdds_large_images.xml'
#: The variables Fast DDS 2 and 3 read their default XML profile from.
PROFILE_VARIABLES = ('FASTRTPS_DEFAULT_PROFILES_FILE', 'FASTDDS_DEFAULT_PROFILES_FILE')


def replay_env(env: Mapping[str, str]) -> dict[str, str]:
    """The replay's environment: `env` with Fast DDS reading the large-images profile.

    Both ends need it (the segment belongs to the sender), so the node, the player and the
    listeners all get it. Left as it is when the user chose a profile or another RMW than
    Fast DDS: theirs wins.
    """
    out = dict(env)
    rmw = out.get('RMW_IMPLEMENTATION') or 'rmw_fastrtps_cpp'
    if rmw != 'rmw_fastrtps_cpp' or any(out.get(v) for v in PROFILE_VARIABLES):
        return out
    out.update(dict.fromkeys(PROFILE_VARIABLES, str(DDS_PROFILE)))
    return out


def wait_for_line(proc: subprocess.Popen, log: Path, needle: str, timeout: float,
                  who: str = 'demo') -> None:
    """Wait until the node's log shows `needle`; stop (naming `who`) if it dies or times out."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if needle in log.read_text(errors='replace'):
            return
        if proc.poll() is not None:
            raise SystemExit(f'{who}: vpr_node stopped during start-up:\n{log.read_text()}')
        time.sleep(0.25)
    raise SystemExit(f'{who}: vpr_node not ready after {timeout:.0f} s; see {log}')


def stop_children(children: Sequence[tuple[str, subprocess.Popen, Any]],
                  who: str = 'demo') -> None:
    """SIGINT the replay's processes, newest first (30 s each, then kill); close their logs."""
    for name, proc, log in reversed(children):
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            print(f'{who}: {name} ignored SIGINT for 30 s; killing it', file=sys.stderr)
            proc.kill()
            proc.wait()
        log.close()


def _settle(diag: Path, node: subprocess.Popen, timeout: float) -> None:
    """Wait until the node's worker is idle and its counts stopped changing (3 polls running).

    The node works through its buffer after the player has finished, for up to a minute when
    verification is slower than the playback; best-effort DDS may drop a few frames, so the
    count is not compared with the bag's frames.
    """
    deadline = time.monotonic() + timeout
    last, stable = None, 0
    while time.monotonic() < deadline:
        time.sleep(1.0)
        if node.poll() is not None:
            return  # it stopped on its own: the exit code says why
        try:
            values = json.loads(diag.read_text())['values']
        except (OSError, ValueError, KeyError):
            continue
        now = (values.get('frames'), values.get('keyframes'), values.get('dropped_keyframes'))
        idle = values.get('worker_busy') is False
        stable = stable + 1 if now == last and idle else 0
        last = now
        if stable >= 3:
            return
    print(f'demo: the node was still busy after {timeout:.0f} s; scoring what it stored',
          file=sys.stderr)


def score_replay(s: Settings, info: Mapping[str, Any]) -> dict[str, Any]:
    """Score what the node published against the bag's ground truth, and feed it to GTSAM.

    `dad_ros.eval.loops.report.write_report` (what `dad_ros posegraph` runs) on the map's
    keyframes: loop-closure precision and recall of the unverified candidates, of
    `~/loop_closure` and of the verified edges (correct within 0.5 m and 5 deg), their
    precision-recall curves, and the pose graph three ways (odometry with simulated drift
    alone, with the verified edges, with the rank-1 candidates as identity transforms). Writes
    `node/posegraph/` (table.md, results.json, loops.jsonl, pr_curve.png, trajectories.png)
    and `node/loop_closures.png`.
    """
    from dad_ros.errors import DadRosError
    from dad_ros.eval.loops import scoring as lp
    from dad_ros.eval.loops.report import write_report
    from dad_ros.eval.loops.settings import ScoringConfig
    from dad_ros.eval.loops.trajectory import load_trajectory, map_keyframes

    node_dir = info['node_dir']
    log = node_dir / 'candidates.jsonl'
    scoring = ScoringConfig(radius_m=s.threshold_m, exclude_recent_s=s.exclude_recent_s)
    report = node_dir / 'posegraph'
    try:
        truth = load_trajectory(info['bag'])
        nodes = map_keyframes(truth, node_dir / 'map')
        records = lp.read_jsonl(log)
        candidates = lp.parse_candidates(records, str(log))
        edges = lp.parse_edges(records, str(log))
        published = lp.parse_loop_topic(records, str(log))
        results = write_report(nodes, report, edges=edges, candidates=candidates,
                               published=published, scoring=scoring,
                               sources={'poses': [str(info['bag'])],
                                        'map': str(node_dir / 'map'), 'edges': str(log),
                                        'candidates': str(log)})
    except DadRosError as err:  # one line, like the CLI: what the node left cannot be scored
        raise SystemExit(f'demo: cannot score the replay: {err}') from None
    judged = lp.judge_loops(nodes, scoring, candidates, edges, published=published)
    plot = node_dir / 'loop_closures.png'
    _plot_loops(truth, nodes, judged, s.threshold_m, plot)
    diag_path = node_dir / 'diagnostics.json'
    diag = json.loads(diag_path.read_text())['values'] if diag_path.is_file() else {}
    return {'frames_in_bag': len(truth), 'keyframes': len(nodes), 'results': results,
            'targets': loop_targets(results), 'diagnostics': diag, 'plot': plot,
            'report': report}


#: Issue 20's demo targets: this share of the revisits verified, ATE at most this ratio.
REVISITS_VERIFIED_TARGET = 0.8
ATE_RATIO_TARGET = 0.15


def loop_targets(results: Mapping[str, Any]) -> dict[str, Any]:
    """Issue 10's and issue 20's demo targets, read off a `write_report` result.

    No wrong loop published: the verified edges' precision by pose (within 0.5 m and 5 deg)
    at least 99 %; and the pose graph: ATE with the verified edges at most half of odometry
    only, SE(3)-aligned (the usual ATE, as evo and the TUM tools report it; the anchored
    figure is in the table too). Issue 20 asks more: at least 80 % of the revisits with a
    correct verified loop, and the ATE ratio at most 0.15.
    """
    by_pose = [r for r in results['loops'] if r['name'] == 'verified edges'
               and r['criterion'].startswith('pose')]
    edges = by_pose[0] if by_pose else None
    runs = {r['name']: r for r in results.get('posegraph', {}).get('runs', [])}
    odometry, verified = runs.get('odometry only'), runs.get('odometry + verified edges')
    ratio = None
    if odometry and verified and odometry['ate_aligned_rmse_m'] > 0:
        ratio = verified['ate_aligned_rmse_m'] / odometry['ate_aligned_rmse_m']
    precision = None if edges is None else edges['precision']
    recall = None if edges is None else edges.get('recall')
    return {'verified_edges': 0 if edges is None else edges['published'],
            'verified_edges_correct': 0 if edges is None else edges['correct'],
            'precision': precision, 'precision_met': precision is not None and precision >= 0.99,
            'ate_ratio_aligned': ratio, 'ate_met': ratio is not None and ratio <= 0.5,
            'revisits_verified': recall,
            'revisits_met': recall is not None and recall >= REVISITS_VERIFIED_TARGET,
            'ate_tight_met': ratio is not None and ratio <= ATE_RATIO_TARGET}


def _plot_loops(track: Any, nodes: Any, judged: Any, radius: float, out: Path) -> None:
    """Where the node closed loops, and query time against matched time.

    Rank-1 candidates (unverified, judged by place) as small dots, verified edges (judged by
    pose) as large markers; the true revisits as hollow circles.
    """
    import numpy as np

    from dad_ros.util.figures import new_figure, save_figure

    xyz, stamps = nodes.positions, nodes.stamps
    t0 = float(stamps[0]) if len(stamps) else 0.0
    fig = new_figure(figsize=(12, 5.5))
    ax, bx = fig.subplots(1, 2)
    ax.plot(track.positions[:, 0], track.positions[:, 1], color='0.7', lw=1,
            label='replayed traversal')
    rows = np.flatnonzero(np.isin(nodes.ids, sorted(judged.revisits)))
    ax.scatter(xyz[rows, 0], xyz[rows, 1], s=40, facecolors='none', edgecolors='tab:blue',
               lw=0.8, label=f'true revisits ({len(rows)} keyframes)')
    rank1 = [j for j in judged.candidates or () if j.rank == 1]
    layers = [(rank1, True, 10, 'o', 'tab:green', f'rank-1 candidate within {radius:g} m'),
              (rank1, False, 10, 'o', 'tab:red', 'rank-1 candidate farther'),
              (judged.edges or (), True, 70, '*', 'darkgreen', 'verified edge, pose correct'),
              (judged.edges or (), False, 70, 'X', 'black', 'verified edge, pose wrong')]
    for items, correct, size, marker, colour, label in layers:
        chosen = [j for j in items if bool(j.correct) == correct]
        q = np.array([j.query_row for j in chosen], dtype=int)
        m = np.array([j.match_row for j in chosen], dtype=int)
        text = f'{label} ({len(chosen)})'
        ax.scatter(xyz[q, 0], xyz[q, 1], s=size, marker=marker, color=colour, label=text)
        bx.scatter(stamps[q] - t0, stamps[m] - t0, s=size, marker=marker, color=colour,
                   label=text)
    ax.set_aspect('equal', adjustable='datalim')
    ax.set(xlabel='x (m)', ylabel='y (m)', title='where the node closed loops')
    ax.legend(loc='best', fontsize=7)
    bx.set(xlabel='query time (s since start)', ylabel='matched keyframe time (s)',
           title='which earlier keyframe each query matched')
    bx.legend(loc='upper left', fontsize=7)
    fig.tight_layout()
    save_figure(fig, out, dpi=100)


# --------------------------------------------------------------------------- summary


def setup_lines(s: Settings) -> list[str]:
    """The demo's setup as Markdown bullets (printed at the start and in summary.md)."""
    return [
        f'- Forest A (seed {s.forest_a.seed}): {s.forest_a.traversals} traversals; training '
        f'{", ".join(s.forest_a.name(i) for i in s.forest_a.train)}, validation '
        f'{s.forest_a.name(s.forest_a.val)}, held out '
        f'{", ".join(s.forest_a.name(i) for i in s.forest_a.held_out)}.',
        f'- Forest B (seed {s.forest_b.seed}, never trained on): evaluated '
        f'{", ".join(s.forest_b.name(i) for i in s.forest_b.held_out)}; {s.replay} replayed '
        'to the node.',
        f'- {s.path_length:g} m loop (about {s.path_length / math.pi:.0f} m across), '
        f'{s.frames} frames of {s.size} (texture detail {s.detail:g}) per traversal, '
        f'{s.speed / s.fps:g} m apart: {(s.frames - 1) / s.fps:.0f} s and '
        f'{(s.frames - 1) * s.speed / s.fps:.0f} m of driving, so the last '
        f'{(s.frames - 1) * s.speed / s.fps - s.path_length:.0f} m revisit the start; network '
        f'input {s.image_size} px.',
        f'- Protocol: true positive within {s.threshold_m:g} m (WildCross: 25 m), intra window '
        f'{s.time_window_s:g} s (WildCross: 600 s), stride {s.stride} (WildCross: 5), training '
        'positives 5 m / 10 deg, negatives beyond 50 m (as WildCross).',
        f'- Training (from the frozen base): DAD {s.dad_epochs} epochs at lr {s.dad_lr:g} '
        f'(F_d and alpha), RGB fine-tuned {s.finetune_epochs} epochs at lr {s.finetune_lr:g} '
        f'(RGB patch embedding), both with photometric augmentation {s.augment:g}; positives '
        f'only from other traversals (--exclude-adjacent-s {s.exclude_adjacent_s:g}), every '
        f'{s.anchor_every}nd frame an anchor, seed {s.train_seed}, CPU; each learning rate was '
        f'picked on validation R@1 of {s.forest_a.name(s.forest_a.val)} (never evaluated), and '
        'the epoch with the best validation R@1 is the one evaluated.',
    ]


def write_summary(out: Path, s: Settings, calib: Mapping[str, Any], replay_info: Mapping,
                  scored: Mapping[str, Any], timings: Mapping[str, float], total_s: float) -> Path:
    """summary.md next to the figures; returns its path."""
    ev = out / 'eval'
    table = (ev / 'table.md').read_text() if (ev / 'table.md').is_file() else '(no table)'
    figures = _figures(out, scored['plot'])
    diag = scored['diagnostics']
    lines = [
        '# dad_ros demo results', '',
        'Synthetic forests (no real data or official weights can be used here); the base model is '
        'the bundled demo stand-in `models/dad_ros_demo_salad.ckpt`, not `dino_salad.ckpt`.', '',
        '## Setup (scaled-down WildCross settings)', '',
        *setup_lines(s), '',
        '## WildCross evaluation (Recall@1 / Recall@5, %)', '', table.strip(), '',
        *verdict_lines(ev / 'results.json'),
        *loop_lines(s, calib, scored),
        '## Figures', '',
        *[f'- `{_rel(p, out)}`' for p in figures], '',
        '## Timings', '',
        markdown_table(['step', 'seconds'], [[k, f'{v:.1f}'] for k, v in timings.items()]
                       + [['total', f'{total_s:.1f}']]), '']
    path = out / 'summary.md'
    atomic_write(path, '\n'.join(lines))
    atomic_write(out / 'summary.json', json.dumps({
        'settings': {k: v for k, v in asdict(s).items() if k != 'extra'},
        'calibration': calib, 'timings': dict(timings), 'total_s': total_s,
        'loop_closures': loop_json(scored),
        'diagnostics': diag, 'frames_in_bag': scored['frames_in_bag'],
        'keyframes': scored['keyframes']}, indent=2, default=str))
    return path


def verdict_lines(results_json: Path) -> list[str]:
    """Each trained model against the base, the verdict computed from this run's numbers."""
    if not results_json.is_file():
        return []
    res = json.loads(results_json.read_text())
    lines = []
    for model, label in (('dad', 'DAD'), ('rgb_finetuned', 'Baseline fine-tuned')):
        parts = []
        for proto in ('intra', 'inter'):
            try:
                mine = res[proto][model]['average']['R@1']
                base = res[proto]['baseline']['average']['R@1']
            except (KeyError, TypeError):
                continue
            if mine is None or base is None:
                continue
            diff = mine - base
            word = 'better than' if diff > 0 else 'worse than' if diff < 0 else 'tied with'
            parts.append(f'{proto}-sequence avg R@1 {mine:.2f} vs {base:.2f}: {word} the base '
                         f'by {abs(diff):.2f} points')
        if parts:
            lines.append(f'- {label}: ' + '; '.join(parts) + '.')
    cpu = cpu_model()
    return [*lines, f'- One seed on one CPU ({cpu}): the spread over seeds and numerical '
            'perturbations is what `scripts/demo_spread.py` measures (README).', '']


def cpu_model(cpuinfo: Path = Path('/proc/cpuinfo')) -> str:
    """The CPU's model name as the kernel reports it: every figure is named with it."""
    try:
        for line in cpuinfo.read_text(errors='replace').splitlines():
            key, _, value = line.partition(':')
            if key.strip() == 'model name':
                return value.strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def loop_lines(s: Settings, calib: Mapping[str, Any], scored: Mapping[str, Any]) -> list[str]:
    """The live-replay part of summary.md: what the node did, the targets, both tables."""
    diag, goal = scored['diagnostics'], scored['targets']
    report = scored['report']
    tables = (report / 'table.md').read_text(encoding='utf-8').strip()
    tables = tables.replace('\n## ', '\n### ').removeprefix('## ').strip()
    ratio = goal['ate_ratio_aligned']
    return [
        '## Live loop closures (vpr_node: DAD student descriptors, verified with SIFT + PnP)',
        '',
        f'Replayed `{s.replay}` with `dad_ros play --rate {s.rate:g}`: '
        f'{scored["frames_in_bag"]} frames in the bag, {diag.get("frames", "?")} RGB-D pairs '
        f'received, {scored["keyframes"]} keyframes stored, '
        f'{diag.get("dropped_keyframes", "?")} keyframes dropped, '
        f'{diag.get("bad_messages", "?")} bad messages, mean latency '
        f'{_num(diag.get("latency_ms"))} ms per keyframe (encoder '
        f'{_num(diag.get("encode_ms"))} ms, features {_num(diag.get("features_ms_p50"))} ms '
        f'p50, verifying one candidate {_num(diag.get("verify_ms_p50"))} / '
        f'{_num(diag.get("verify_ms_p95"))} ms p50 / p95). '
        f'Verification accepted {diag.get("verified_loops", "?")} candidates and rejected '
        f'{diag.get("rejected_candidates", "?")}. '
        f'min_score {calib["min_score"]:.4f} ({calib.get("rule", "best F1")} on training '
        'traversal '
        f'{calib["traversal"]}: {calib["accepted"]} best matches accepted, '
        f'{_pct(calib["precision"])} of them correct, recall {_pct(calib["recall"])} of '
        f'{calib["revisits"]} revisits), exclude_recent_s {s.exclude_recent_s:g}, top_k '
        f'{s.top_k}.', '',
        f'- No wrong loop published (target: precision >= 99 %): '
        f'{goal["verified_edges_correct"]} of {goal["verified_edges"]} verified loops correct '
        f'within 0.5 m and 5 deg ({_pct(goal["precision"])}): '
        f'**{"met" if goal["precision_met"] else "not met"}**.',
        f'- ATE with the verified edges at most half of odometry only (SE(3)-aligned ATE RMSE): '
        f'{"n/a" if ratio is None else f"{ratio:.2f}x"}: '
        f'**{"met" if goal["ate_met"] else "not met"}**.',
        f'- Revisits ending as a correct verified loop (issue 20: at least '
        f'{REVISITS_VERIFIED_TARGET:.0%}): {_pct(goal["revisits_verified"])}: '
        f'**{"met" if goal["revisits_met"] else "not met"}**; ATE ratio at most '
        f'{ATE_RATIO_TARGET:.2f}x: **{"met" if goal["ate_tight_met"] else "not met"}**.', '',
        f'### {tables}', '',
    ]


def loop_json(scored: Mapping[str, Any]) -> dict[str, Any]:
    """The live-replay part of summary.json (the curves stay in node/posegraph/results.json)."""
    results = scored['results']
    return {'targets': scored['targets'], 'keyframes': scored['keyframes'],
            'loops': [{k: v for k, v in row.items() if k != 'curve'}
                      for row in results['loops']],
            'posegraph': results.get('posegraph', {}).get('runs', []),
            'report': str(scored['report'])}


def _figures(out: Path, loop_plot: Path) -> list[Path]:
    ev = out / 'eval'
    report = loop_plot.parent / 'posegraph'
    return [*sorted(ev.glob('*.png')), *sorted((out / 'runs').glob('*/curves.png')), loop_plot,
            report / 'pr_curve.png', report / 'trajectories.png']


def _num(value: Any) -> str:
    try:
        return f'{float(value):.1f}'
    except (TypeError, ValueError):
        return '?'


def _rel(path: Path, out: Path) -> str:
    try:
        return str(Path(path).relative_to(out))
    except ValueError:
        return str(path)


# --------------------------------------------------------------------------- entry points


def make_base(out: Path) -> int:
    """Reproduce the bundled base model (scripts/demo_base.py) and compare fingerprints.

    Exit code 1 when the result differs from `models/dad_ros_demo_salad.ckpt`.
    """
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import demo_base

    return demo_base.main([str(out), '--against', str(BASE_CKPT)])


def run_demo(out: Path, s: Settings, base: Path, domain_id: int, skip_node: bool) -> int:
    """The whole demo; prints where every figure is and writes summary.md."""
    t0 = time.perf_counter()
    if not base.is_file():
        raise SystemExit(f'demo: base model {base} not found (make-base: scripts/demo.py '
                         '--make-base DIR)')
    out.mkdir(parents=True, exist_ok=True)
    runner = Runner(out, domain_id)
    print(f'dad_ros demo -> {out}\nbase model: {_short(str(base))} (demo stand-in for '
          'dino_salad.ckpt)\nsettings (scaled-down WildCross):')
    print('\n'.join(setup_lines(s)))
    _stage('1/5 synthetic forests')
    data_a, data_b = synthesize(runner, s)
    _stage('2/5 training DAD and the RGB fine-tuned baseline from the base model')
    dad, ft = train(runner, s, data_a, base)
    _stage('3/5 WildCross evaluation on held-out traversals of A and on forest B')
    runner.run('eval', runner.dad_ros(eval_args(s, data_a, data_b, base, dad, ft,
                                                out / 'eval')))
    calib: dict[str, Any] = {'min_score': s.min_score, 'traversal': '(fixed)',
                             'rule': 'set in Settings', 'accepted': 0,
                             'frames_scored': 0, 'revisits': 0, 'precision': math.nan,
                             'recall': math.nan}
    if s.min_score <= 0:
        t1 = time.perf_counter()
        calib = calibrate(s, data_a, base, dad)[1]
        runner.timings['calibrate'] = time.perf_counter() - t1
    if skip_node:
        print('--skip-node: no node replay')
        return 0
    _stage(f'4/5 vpr_node live, verifying: replaying {s.replay} (forest B, held out)')
    info = replay(runner, s, data_b, base, dad, calib['min_score'])
    _stage('5/5 loop closures and the pose graph (GTSAM) against ground truth')
    scored = score_replay(s, info)
    path = write_summary(out, s, calib, info, scored, runner.timings, time.perf_counter() - t0)
    print(path.read_text())
    print('figures:')
    for fig in _figures(out, scored['plot']):
        print(f'  {fig}')
    print(f'summary: {path}  (and summary.json)')
    return 0


def parse_args(argv: Sequence[str]) -> argparse.Namespace:
    """Flags of the demo orchestrator."""
    p = argparse.ArgumentParser(prog='demo.py', description=__doc__.splitlines()[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument('--out', type=Path, default=ROOT / 'demo_out',
                   help='output folder (data, runs, eval, node, summary.md)')
    p.add_argument('--base', type=Path, default=BASE_CKPT,
                   help='base SALAD checkpoint (the bundled demo stand-in by default)')
    p.add_argument('--domain-id', type=int, default=None,
                   help='ROS_DOMAIN_ID of the demo graph (default: derived from the pid)')
    p.add_argument('--skip-node', action='store_true', help='stop after the evaluation')
    p.add_argument('--quick', action='store_true',
                   help='smoke run: a 300 m loop, 200 frames, 1 epoch (numbers mean nothing)')
    p.add_argument('--make-base', type=Path, metavar='DIR', default=None,
                   help='instead of the demo, reproduce the bundled base model in DIR')
    return p.parse_args(argv)


def _interrupt(*_: Any) -> None:
    raise KeyboardInterrupt


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of `make demo`."""
    args = parse_args(sys.argv[1:] if argv is None else argv)
    # SIGTERM unwinds like Ctrl-C, so the children are stopped and nothing is left running.
    signal.signal(signal.SIGTERM, _interrupt)
    if args.make_base is not None:
        return make_base(args.make_base.resolve())
    domain = args.domain_id if args.domain_id is not None else 100 + os.getpid() % 100
    settings = QUICK if args.quick else Settings()
    return run_demo(args.out.resolve(), settings, args.base.resolve(), domain, args.skip_node)


if __name__ == '__main__':
    sys.exit(main())
