"""Settings several places start from agree, and the commands' --help stays numpy-free."""

from __future__ import annotations

import argparse
import inspect
import subprocess
import sys
import textwrap
from pathlib import Path

from dad_ros.pipeline.node_config import NodeConfig


def _parser_defaults(module) -> dict[str, object]:
    parser = argparse.ArgumentParser()
    module.add_arguments(parser)
    return {a.dest: a.default for a in parser._actions}


def test_loop_scoring_starts_from_the_node_wildcross_and_issue_bars() -> None:
    from dad_ros.eval.loops.scoring import ScoringConfig
    from dad_ros.eval.loops.simulate import LoopSimulation
    from dad_ros.eval.retrieval.wildcross import Protocol
    from dad_ros.sim import evaluate

    scoring = ScoringConfig()
    assert scoring.exclude_recent_s == NodeConfig().exclude_recent_s
    assert LoopSimulation().exclude_recent_s == NodeConfig().exclude_recent_s
    assert scoring.radius_m == Protocol().threshold == LoopSimulation().candidate_radius_m
    assert (evaluate.WRONG_T, evaluate.WRONG_R) == (scoring.max_translation_m,
                                                    scoring.max_rotation_deg)


def test_command_flags_default_to_the_library_settings() -> None:
    from dad_ros.commands import posegraph, verify
    from dad_ros.eval.loops.posegraph import DriftModel, GraphSettings
    from dad_ros.eval.loops.settings import ScoringConfig
    from dad_ros.verify.io import DEFAULT_DEPTH_SCALE

    flags = _parser_defaults(posegraph)
    s, g, d = ScoringConfig(), GraphSettings(), DriftModel()
    assert (flags['radius'], flags['exclude_recent'], flags['stamp_tolerance']) == (
        s.radius_m, s.exclude_recent_s, s.tolerance_s)
    assert (flags['max_edge_error_m'], flags['max_edge_error_deg']) == (
        s.max_translation_m, s.max_rotation_deg)
    assert (flags['kernel'], flags['kernel_k'], flags['seed'], flags['candidate_ranks']) == (
        g.kernel, g.kernel_k, g.seed, g.candidate_max_rank)
    assert (flags['drift'], flags['heading_drift'], flags['tilt_drift']) == (
        d.translation_frac, d.heading_deg_per_sqrt_m, d.tilt_deg_per_sqrt_m)
    assert _parser_defaults(verify)['depth_scale'] == DEFAULT_DEPTH_SCALE


def test_match_features_defaults_are_the_verifier_settings() -> None:
    from dad_ros.verify import VerifyConfig, match_features

    params = inspect.signature(match_features).parameters
    assert params['ratio'].default == VerifyConfig().ratio
    assert params['mutual'].default == VerifyConfig().mutual


def test_posegraph_and_verify_help_import_no_numpy() -> None:
    code = textwrap.dedent("""
        import argparse, sys
        from dad_ros.commands import posegraph, verify
        for module in (posegraph, verify):
            module.add_arguments(argparse.ArgumentParser())
        heavy = [m for m in ('numpy', 'torch', 'cv2') if m in sys.modules]
        assert not heavy, heavy
    """)
    subprocess.run([sys.executable, '-c', code], check=True)



def _docs_table(path: str, heading: str) -> dict[str, str]:
    """`setting -> default` of the first Markdown table after `heading` in a docs file."""
    text = (Path(__file__).parents[1] / path).read_text(encoding='utf-8')
    rows: dict[str, str] = {}
    for line in text.split(heading, 1)[1].splitlines():
        cells = [c.strip() for c in line.strip().strip('|').split('|')]
        if line.startswith('|') and len(cells) >= 2 and cells[0].startswith('`'):
            rows[cells[0].strip('`')] = cells[1].strip('`')
        elif rows and not line.startswith('|'):
            break
    return rows


def test_docs_selector_table_is_the_code() -> None:
    """docs/map.md lists every SelectorConfig field at the default the code gives it."""
    import dataclasses

    from dad_ros.mapping.selector_config import SelectorConfig

    table = _docs_table('docs/map.md', '## Loop-closure candidates')
    fields = {f.name: f.default for f in dataclasses.fields(SelectorConfig)}
    assert set(table) == set(fields)
    for name, default in fields.items():
        shown = table[name]
        assert (shown == default) if isinstance(default, str) else float(shown) == default, name


def test_node_parameters_reference_the_library_defaults() -> None:
    """The selector and the verification step own their defaults; NodeConfig starts from them."""
    from dad_ros.mapping.selector_config import SelectorConfig
    from dad_ros.verify.config import StepConfig

    node, sel, step = NodeConfig(), SelectorConfig(), StepConfig()
    assert (node.min_score, node.top_k, node.exclude_recent_s, node.exclude_recent_m,
            node.exclude_scope, node.duplicate_window_s, node.duplicate_radius_m,
            node.match_consistency_frames, node.consistency_tolerance_s) == (
        sel.min_score, sel.top_k, sel.exclude_recent_s, sel.exclude_recent_m, sel.exclude_scope,
        sel.duplicate_window_s, sel.duplicate_radius_m, sel.match_consistency_frames,
        sel.consistency_tolerance_s)
    assert (node.verify_max_loops, node.verify_unverifiable, node.verify_consistency_frames,
            node.verify_consistency_m, node.verify_consistency_deg) == (
        step.max_loops, step.unverifiable, step.consistency_frames, step.consistency_m,
        step.consistency_deg)


def _adapter_fields() -> dict[str, list[tuple[str, str]]]:
    """node parameter -> [(library class, field)] it is passed to in pipeline/assemble.py."""
    import ast

    from dad_ros.pipeline import assemble

    tree = ast.parse(Path(assemble.__file__).read_text(encoding='utf-8'))
    fed: dict[str, list[tuple[str, str]]] = {}
    for call in ast.walk(tree):
        if not (isinstance(call, ast.Call) and isinstance(call.func, ast.Name)
                and call.func.id.endswith('Config')):
            continue
        for kw in call.keywords:
            value = kw.value
            if (kw.arg and isinstance(value, ast.Attribute) and isinstance(value.value, ast.Name)
                    and value.value.id == 'config'):
                fed.setdefault(value.attr, []).append((call.func.id, kw.arg))
    return fed


def test_node_parameters_fed_to_a_library_take_its_default_not_a_copy() -> None:
    """No library default is written twice: NodeConfig's `param()` names the library's field.

    For every node parameter pipeline/assemble.py passes into SelectorConfig, StepConfig or
    VerifyConfig, the default in node_config.py is `<Class>.<field>` (or the very constant
    the library's field defaults to), never a literal that could drift.
    """
    import ast
    import dataclasses

    from dad_ros.mapping.selector_config import SelectorConfig
    from dad_ros.pipeline import node_config
    from dad_ros.verify.config import StepConfig, VerifyConfig

    classes = {c.__name__: c for c in (SelectorConfig, StepConfig, VerifyConfig)}
    fed = _adapter_fields()
    assert {'min_score', 'match_consistency_frames', 'verify_consistency_frames',
            'verify_min_inliers', 'camera_to_base'} <= set(fed)
    tree = ast.parse(Path(node_config.__file__).read_text(encoding='utf-8'))
    cls = next(n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == 'NodeConfig')
    defaults = {n.target.id: n.value.args[0] for n in cls.body
                if isinstance(n, ast.AnnAssign) and isinstance(n.target, ast.Name)
                and isinstance(n.value, ast.Call) and n.value.args}
    for name, targets in fed.items():
        expr = defaults[name]
        ok = []
        for class_name, field_name in targets:
            lib_default = {f.name: f.default
                           for f in dataclasses.fields(classes[class_name])}[field_name]
            ok.append((isinstance(expr, ast.Attribute) and isinstance(expr.value, ast.Name)
                       and (expr.value.id, expr.attr) == (class_name, field_name))
                      or (isinstance(expr, ast.Name)
                          and getattr(node_config, expr.id) is lib_default))
        assert any(ok), f'NodeConfig.{name} repeats a default of {targets} ({ast.unparse(expr)})'


def test_node_defaults_build_the_library_defaults() -> None:
    """Default node settings give the selector and the verification step their own defaults."""
    from dad_ros.mapping.selector_config import SelectorConfig
    from dad_ros.pipeline.assemble import selector_config, step_config
    from dad_ros.verify.config import StepConfig

    assert selector_config(NodeConfig()) == SelectorConfig()
    # consistency_tolerance_s feeds both; the node's value is the selector's
    assert step_config(NodeConfig()) == StepConfig()


def _table_rows(path: str, heading: str) -> list[list[str]]:
    """The cells of the first Markdown table after `heading`, header and rule left out."""
    text = (Path(__file__).parents[1] / path).read_text(encoding='utf-8')
    start = text.rfind('\n', 0, text.index(heading)) + 1  # the heading may be the header row
    rows: list[list[str]] = []
    for line in text[start:].splitlines():
        if line.startswith('|'):
            rows.append([c.strip() for c in line.strip().strip('|').split(' | ')])
        elif rows:
            break
    return rows[2:]


def _shown(text: str) -> object:
    """A default as the docs write it: on/off, a number with an optional unit, or a word."""
    if text in ('on', 'off'):
        return text == 'on'
    try:
        return float(text.split()[0])
    except ValueError:
        return text


def test_docs_verify_table_is_the_code() -> None:
    """docs/verify.md lists every VerifyConfig field once, at the default the code gives it."""
    import dataclasses

    from dad_ros.verify.config import VerifyConfig

    shown: dict[str, object] = {}
    for names, values, *_ in _table_rows('docs/verify.md', '## Parameters (`VerifyConfig`)'):
        keys = [n.strip().strip('`') for n in names.split(',')]
        cells = [v.strip() for v in values.split(',')]
        assert len(keys) == len(cells), names
        for key, cell in zip(keys, cells, strict=True):
            assert key not in shown, f'{key} is listed twice'
            shown[key] = _shown(cell)
    fields = {f.name: f.default for f in dataclasses.fields(VerifyConfig)}
    assert set(shown) == set(fields)
    for name, default in fields.items():
        assert shown[name] == default, f'{name}: docs say {shown[name]!r}, code {default!r}'


def test_docs_demo_flags_table_is_the_script() -> None:
    """docs/demo.md lists every flag of scripts/demo.py with the default it has."""
    import importlib.util

    root = Path(__file__).parents[1]
    spec = importlib.util.spec_from_file_location('demo_script', root / 'scripts' / 'demo.py')
    assert spec is not None and spec.loader is not None
    demo = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = demo  # its dataclasses look their module up
    try:
        spec.loader.exec_module(demo)
    finally:
        del sys.modules[spec.name]
    flags = vars(demo.parse_args([]))
    shown = {}
    for flag, default, *_ in _table_rows('docs/demo.md', '| flag | default | what |'):
        shown[flag.strip('`').split()[0].removeprefix('--').replace('-', '_')] = default
    assert set(shown) == set(flags)
    for name, value in flags.items():
        cell = shown[name].strip('`')
        if isinstance(value, bool):
            assert cell == ('on' if value else 'off'), name
        elif isinstance(value, Path):
            assert cell.rstrip('/') == value.relative_to(root).as_posix(), name
        else:  # None: chosen at run time (the cell says how) or not set (empty)
            assert value is None, name


def test_docs_depth_table_names_the_real_settings() -> None:
    """docs/depth.md's settings table: the node's parameters and the commands' flags exist."""
    import argparse
    import re

    from dad_ros.depth.settings import DEFAULT_INPUT_SIZE, add_depth_arguments
    from dad_ros.pipeline.node_config import SPECS
    from dad_ros.train.config import TrainConfig

    parser = argparse.ArgumentParser()
    add_depth_arguments(parser)
    cli = {s for a in parser._actions for s in a.option_strings}
    train = {'--' + f.replace('_', '-') for f in TrainConfig.__dataclass_fields__}
    rows = {r[0]: r[1:] for r in _table_rows('docs/depth.md', '| | depth source |')}
    known = {'`vpr_node`': set(SPECS), '`dad_ros train`': train,
             '`dad_ros eval`, `embed`': cli}
    assert set(rows) == set(known)
    for row, cells in rows.items():
        for cell in cells:
            for name in re.findall(r'`([-\w]+)', cell):
                assert name in known[row], f'{row}: {name} is no setting'
    assert f'({DEFAULT_INPUT_SIZE})' in rows['`dad_ros train`'][4]
