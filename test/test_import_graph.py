"""The import graph of dad_ros has no cycle and runs one way, down the layers of its parts.

Every `import` counts, at module level or inside a function (a deferred import is still a
dependency: it only hides the cycle until the function runs). The runtime-cycle tests skip those
under `if TYPE_CHECKING:`, which never execute; the layer tests (`LAYERS`) and the type-only
cycle test count them, since an annotation that climbs is still an arrow the wrong way. The
graph is read from the source with `ast`, so the test needs no import of the package and names
each offending edge or cycle it finds.
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

import dad_ros

ROOT = Path(dad_ros.__file__).parent


def module_files() -> dict[str, Path]:
    """Module name -> file, for every module and package of dad_ros."""
    out = {}
    for path in sorted(ROOT.rglob('*.py')):
        parts = ['dad_ros', *path.relative_to(ROOT).with_suffix('').parts]
        if parts[-1] == '__init__':
            parts.pop()
        out['.'.join(parts)] = path
    return out


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == 'TYPE_CHECKING') or (
        isinstance(test, ast.Attribute) and test.attr == 'TYPE_CHECKING')


def _import_nodes(tree: ast.AST) -> Iterator[ast.Import | ast.ImportFrom]:
    """Every import statement outside `if TYPE_CHECKING:` blocks, at any depth."""
    stack: list[ast.AST] = [tree]
    while stack:
        node = stack.pop()
        if isinstance(node, ast.If) and _is_type_checking(node.test):
            stack.extend(node.orelse)
            continue
        if isinstance(node, ast.Import | ast.ImportFrom):
            yield node
        stack.extend(ast.iter_child_nodes(node))


def _all_import_nodes(tree: ast.AST) -> Iterator[ast.Import | ast.ImportFrom]:
    """Every import statement, TYPE_CHECKING blocks included."""
    for node in ast.walk(tree):
        if isinstance(node, ast.Import | ast.ImportFrom):
            yield node


def _resolve(name: str, modules: dict[str, Path]) -> str | None:
    """The dad_ros module an imported dotted name lands in (itself, or its nearest parent)."""
    while name and name not in modules:
        name = name.rpartition('.')[0]
    return name or None


def imports_of(module: str, path: Path, modules: dict[str, Path],
               type_checking: bool = False) -> set[str]:
    """dad_ros modules `module` imports (submodules named by `from pkg import sub` included).

    With `type_checking`, imports under `if TYPE_CHECKING:` count too.
    """
    package = module if path.name == '__init__.py' else module.rpartition('.')[0]
    found: set[str] = set()
    tree = ast.parse(path.read_text(), str(path))
    for node in (_all_import_nodes if type_checking else _import_nodes)(tree):
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        else:
            base = node.module or ''
            if node.level:
                anchor = package.split('.')
                anchor = anchor[:len(anchor) - node.level + 1]
                base = '.'.join([*anchor, base] if base else anchor)
            targets = [f'{base}.{alias.name}' for alias in node.names]
        for target in targets:
            hit = _resolve(target, modules)
            if hit is not None and hit != module:
                found.add(hit)
    return found


def module_graph(type_checking: bool = False) -> dict[str, set[str]]:
    """Module -> the dad_ros modules it imports (TYPE_CHECKING ones too with `type_checking`)."""
    modules = module_files()
    return {name: imports_of(name, path, modules, type_checking)
            for name, path in modules.items()}


def package_graph(graph: dict[str, set[str]]) -> dict[str, set[str]]:
    """The same graph with every module folded into its top-level part (dad_ros.train ...)."""
    def part(name: str) -> str:
        return '.'.join(name.split('.')[:2])

    out: dict[str, set[str]] = {}
    for name, targets in graph.items():
        out.setdefault(part(name), set()).update(part(t) for t in targets if part(t) != part(name))
    return out


def find_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """One cycle (a path that returns to its start) per strongly connected component."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    components: list[set[str]] = []

    def visit(v: str) -> None:  # Tarjan's algorithm; the graph is small, recursion is fine
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = set()
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.add(w)
                if w == v:
                    break
            if len(comp) > 1:
                components.append(comp)

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return [_cycle_in(comp, graph) for comp in components]


def _cycle_in(comp: set[str], graph: dict[str, set[str]]) -> list[str]:
    """A shortest cycle through the smallest name of a strongly connected component."""
    start = min(comp)
    paths = {start: [start]}
    frontier = [start]
    while frontier:
        nxt = []
        for v in frontier:
            for w in sorted(graph.get(v, set()) & comp):
                if w == start:
                    return [*paths[v], start]
                if w not in paths:
                    paths[w] = [*paths[v], w]
                    nxt.append(w)
        frontier = nxt
    raise AssertionError(f'no cycle in component {sorted(comp)}')


def _describe(cycles: list[list[str]]) -> str:
    return '; '.join(' -> '.join(c) for c in cycles)


def test_no_import_cycle_between_modules() -> None:
    cycles = find_cycles(module_graph())
    assert not cycles, f'import cycles: {_describe(cycles)}'


def test_no_import_cycle_between_subpackages() -> None:
    cycles = find_cycles(package_graph(module_graph()))
    assert not cycles, f'import cycles between subpackages: {_describe(cycles)}'


def test_the_graph_sees_deferred_imports_and_skips_type_checking_ones(tmp_path: Path) -> None:
    """The reader itself: a function-level import is an edge, a TYPE_CHECKING one is not."""
    modules = {'dad_ros.a': tmp_path / 'a.py', 'dad_ros.b': tmp_path / 'b.py',
               'dad_ros.c': tmp_path / 'c.py', 'dad_ros.pkg': tmp_path / 'pkg' / '__init__.py',
               'dad_ros.pkg.sub': tmp_path / 'pkg' / 'sub.py'}
    src = {'a': 'def f():\n    from dad_ros.b import thing\n',
           'b': 'from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    import dad_ros.a\n'
                'else:\n    import dad_ros.c\nimport dad_ros.a\n',
           'c': 'from .pkg import sub, not_a_module\nimport numpy\n'}
    for name, text in src.items():
        (tmp_path / f'{name}.py').write_text(text)
    graph = {m: imports_of(m, p, modules) for m, p in modules.items() if p.exists()}
    assert graph == {'dad_ros.a': {'dad_ros.b'}, 'dad_ros.b': {'dad_ros.a', 'dad_ros.c'},
                     'dad_ros.c': {'dad_ros.pkg', 'dad_ros.pkg.sub'}}
    assert find_cycles(graph) == [['dad_ros.a', 'dad_ros.b', 'dad_ros.a']]
    assert find_cycles(package_graph({'dad_ros.x.m': {'dad_ros.y.n'},
                                      'dad_ros.y.n': {'dad_ros.x.k'}})) == [
        ['dad_ros.x', 'dad_ros.y', 'dad_ros.x']]


# The allowed direction between the parts of dad_ros, written once: a part may import the parts
# of any later layer, never one of its own layer or an earlier one. TYPE_CHECKING imports count
# (an annotation that climbs is still an arrow the wrong way). A new part must be placed here.
LAYERS: tuple[tuple[str, ...], ...] = (
    ('__main__',),
    ('cli', 'commands', 'config', 'recognizer'),  # entry points; config/recognizer: shims
    ('ros', 'params'),  # the rclpy edge; the generated-files writer
    ('pipeline',),  # node settings, keyframe gate, recognizer, offline replay
    ('train',),
    ('eval', 'sim'),  # retrieval and loop evaluation; the synthetic lab
    ('depth', 'frames'),  # Depth Anything V2; the preprocessed-frame cache
    ('mapping', 'verify', 'model'),
    ('data',),
    ('util',),
    ('defaults', 'errors'),
)
#: Sub-rooms of one part that must not import each other.
APART = (('dad_ros.eval.retrieval', 'dad_ros.eval.loops'),)


def _part(module: str) -> str:
    return module.split('.')[1] if '.' in module else ''


def forbidden_edges(graph: dict[str, set[str]]) -> list[str]:
    """`a -> b (why)` for every import between parts that LAYERS does not allow."""
    rank = {part: i for i, layer in enumerate(LAYERS) for part in layer}
    bad = []
    for source, targets in sorted(graph.items()):
        a = _part(source)
        for target in sorted(targets):
            b = _part(target)
            if not a or not b or a == b:
                continue
            if a not in rank or b not in rank:
                missing = a if a not in rank else b
                bad.append(f'{source} -> {target} (part {missing} not in LAYERS)')
            elif rank[b] <= rank[a]:
                bad.append(f'{source} -> {target} ({a} may not import {b})')
    return bad


def test_imports_run_down_the_layers() -> None:
    bad = forbidden_edges(module_graph(type_checking=True))
    assert not bad, 'imports against the layers:\n' + '\n'.join(bad)


def test_every_part_is_placed_in_a_layer() -> None:
    parts = {_part(m) for m in module_files()} - {''}
    placed = {p for layer in LAYERS for p in layer}
    assert parts == placed, f'missing: {sorted(parts - placed)}, gone: {sorted(placed - parts)}'


def test_rooms_kept_apart_do_not_import_each_other() -> None:
    graph = module_graph(type_checking=True)
    bad = [f'{s} -> {t}' for s, ts in graph.items() for t in ts for x, y in APART
           if (s.startswith(x) and t.startswith(y)) or (s.startswith(y) and t.startswith(x))]
    assert not bad, bad


def test_no_type_only_cycle_between_modules() -> None:
    cycles = find_cycles(module_graph(type_checking=True))
    assert not cycles, f'import cycles (TYPE_CHECKING included): {_describe(cycles)}'


def test_the_layer_check_catches_upward_and_same_layer_edges() -> None:
    graph = {'dad_ros.data.x': {'dad_ros.model.y', 'dad_ros.util.z'},
             'dad_ros.mapping.a': {'dad_ros.verify.b'},
             'dad_ros.ros.n': {'dad_ros.pipeline.r'}}
    assert forbidden_edges(graph) == [
        'dad_ros.data.x -> dad_ros.model.y (data may not import model)',
        'dad_ros.mapping.a -> dad_ros.verify.b (mapping may not import verify)']
