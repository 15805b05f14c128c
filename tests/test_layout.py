"""The package's form: no import circles (function-level imports included), no function over 100
lines and at most 10 over 50 (the settings' count: tests/test_config.py)."""
import ast
from collections import defaultdict
from pathlib import Path

import rmm_torch

PACKAGE = Path(rmm_torch.__file__).parent


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _modules():
    return {_module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def _imports(name: str, path: Path, known) -> set:
    """The rmm_torch modules that module ``name`` imports, anywhere in its body."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names if a.name in known}
        elif isinstance(node, ast.ImportFrom):
            base = package
            for _ in range(max(node.level - 1, 0)):
                base = base.rpartition(".")[0]
            target = (f"{base}.{node.module}" if node.module else base) if node.level else node.module
            for alias in node.names:  # `from pkg import submodule` imports the submodule
                sub = f"{target}.{alias.name}"
                out.add(sub if sub in known else target)
    # importing a.b.c runs the package inits a and a.b first: they are imported too
    out |= {m.rsplit(".", k)[0] for m in set(out) for k in range(1, m.count(".") + 1)}
    return {m for m in out if m in known and m != name}


def _cycles(graph):
    """Every strongly connected component with more than one module (Tarjan)."""
    index, low, stack, on, found = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            part = []
            while True:
                w = stack.pop()
                on.discard(w)
                part.append(w)
                if w == v:
                    break
            if len(part) > 1:
                found.append(sorted(part))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def _graph():
    modules = _modules()
    graph = defaultdict(set)
    for name, path in modules.items():
        # every module runs its ancestor packages' __init__ first, whatever it imports: that is
        # Python's import order, not a dependency, so edges to a module's own ancestors are left out
        graph[name] = {m for m in _imports(name, path, modules) if not name.startswith(m + ".")}
    return graph


def test_the_import_graph_has_no_circles():
    assert _cycles(_graph()) == []


def test_the_circle_finder_finds_a_circle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def _function_lengths():
    for path in sorted(PACKAGE.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                start = min([d.lineno for d in node.decorator_list] + [node.lineno])
                yield f"{path.relative_to(PACKAGE)}:{node.lineno} {node.name}", node.end_lineno - start + 1


def test_no_function_is_over_100_lines_and_at_most_10_are_over_50():
    lengths = dict(_function_lengths())
    assert len(lengths) > 100  # the walk saw the package
    assert {k: n for k, n in lengths.items() if n > 100} == {}
    long = {k: n for k, n in lengths.items() if n > 50}
    assert len(long) <= 10, long

