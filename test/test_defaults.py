"""Settings several places start from agree, and the commands' --help stays numpy-free."""

from __future__ import annotations

import argparse
import inspect
import subprocess
import sys
import textwrap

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
    from pathlib import Path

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
