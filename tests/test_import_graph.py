"""The package's import graph, read with ``ast`` (nothing is imported): no cycle, ``studies``
imported only by itself (and by the CLIs outside the package), ``evaluation`` importing nothing
from ``inference`` or ``studies``, and every import inside a
function either of an optional dependency or explained by a comment on its line or the one
above (a measured start-up cost, a backend to pick first, ...)."""

from __future__ import annotations

import ast
import dataclasses
import io
import tokenize
from pathlib import Path

import pytest

PACKAGE_ROOT = Path(__file__).resolve().parents[1] / "graspformer_jax"
#: Top-level modules that a function may import without a comment: optional dependencies
#: (torch: experiments.import_swin's .pth reader; tensorboard: the event viewer; aiohttp: the
#: HTTP service, pyproject's ``serve`` extra; timm: the benchmarks' reference model;
#: onnxruntime, onnx, jax2onnx: the ``onnx`` and ``onnx-export`` extras) and one measured
#: start-up cost: matplotlib (``import matplotlib.pyplot`` took 1.2-3.4 s on the project's
#: 2-core CI machine, and picks a backend), imported only by the functions that plot.
OPTIONAL_MODULES = frozenset({"torch", "tensorboard", "tensorboardX", "aiohttp", "timm",
                              "matplotlib", "onnxruntime", "onnx", "jax2onnx"})


@dataclasses.dataclass(frozen=True)
class Import:
    """One import statement's target module inside the scanned package (or outside it)."""

    importer: str  # dotted name of the importing module
    target: str  # dotted name of the imported module (the longest known prefix)
    line: int
    in_function: bool
    explained: bool  # a comment on its line(s), or a comment line just above


def module_names(root: Path, package: str) -> dict[str, Path]:
    """``{dotted module name: file}`` of every ``.py`` file under ``root`` (the package
    ``package``); a package's ``__init__.py`` is the package's own name."""
    names = {}
    for path in sorted(root.rglob("*.py")):
        parts = [package, *path.relative_to(root).with_suffix("").parts]
        if parts[-1] == "__init__":
            parts = parts[:-1]
        names[".".join(parts)] = path
    return names


def _comment_lines(source: str) -> tuple[set[int], set[int]]:
    """Line numbers that hold a ``#`` comment, and those that hold nothing else."""
    anywhere, alone = set(), set()
    for token in tokenize.generate_tokens(io.StringIO(source).readline):
        if token.type == tokenize.COMMENT:
            anywhere.add(token.start[0])
            if token.line.strip().startswith("#"):
                alone.add(token.start[0])
    return anywhere, alone


def _base_package(module: str, is_package: bool, level: int) -> str:
    """The package a ``level``-dot relative import in ``module`` starts from."""
    parts = module.split(".") if is_package else module.split(".")[:-1]
    return ".".join(parts[: len(parts) - (level - 1)] if level > 1 else parts)


def _targets(node: ast.Import | ast.ImportFrom, module: str, is_package: bool,
             known: set[str]) -> list[str]:
    """The dotted modules one import statement loads: ``from pkg import sub`` names the
    submodule when ``pkg.sub`` is a module, else ``pkg``; relative imports resolved."""
    if isinstance(node, ast.Import):
        return [alias.name for alias in node.names]
    base = node.module or ""
    if node.level:
        start = _base_package(module, is_package, node.level)
        base = f"{start}.{base}" if base else start
    found = [f"{base}.{alias.name}" for alias in node.names if f"{base}.{alias.name}" in known]
    return found if len(found) == len(node.names) else [base, *found]


def _in_known(name: str, known: set[str]) -> str | None:
    """The longest prefix of ``name`` that is a known module (None: outside the package)."""
    parts = name.split(".")
    for n in range(len(parts), 0, -1):
        prefix = ".".join(parts[:n])
        if prefix in known:
            return prefix
    return None


def scan_imports(root: Path, package: str) -> list[Import]:
    """Every import statement of every module under ``root``, module- and function-level."""
    names = module_names(root, package)
    known = set(names)
    found = []
    for module, path in names.items():
        source = path.read_text()
        comments, comment_only = _comment_lines(source)
        tree = ast.parse(source, filename=str(path))
        functions = [n for n in ast.walk(tree)
                     if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda))]
        in_function = {id(sub) for f in functions for sub in ast.walk(f)}
        for node in ast.walk(tree):
            if not isinstance(node, (ast.Import, ast.ImportFrom)):
                continue
            span = set(range(node.lineno, (node.end_lineno or node.lineno) + 1))
            explained = bool(span & comments) or node.lineno - 1 in comment_only
            for target in _targets(node, module, path.name == "__init__.py", known):
                inside = _in_known(target, known)
                found.append(Import(module, inside or target, node.lineno,
                                    id(node) in in_function, explained))
    return found


def import_graph(imports: list[Import], known: set[str]) -> dict[str, set[str]]:
    """``{module: modules it imports}`` inside the package. Importing ``a.b.c`` also runs
    ``a/__init__`` and ``a/b/__init__``: an edge to each, except to the importer's own
    enclosing packages (already being initialised when the importer runs)."""
    graph: dict[str, set[str]] = {name: set() for name in known}
    for imp in imports:
        if imp.target not in known:
            continue
        parts = imp.target.split(".")
        for n in range(1, len(parts) + 1):
            target = ".".join(parts[:n])
            enclosing = imp.importer == target or imp.importer.startswith(target + ".")
            if target in known and target != imp.importer and not (n < len(parts) and enclosing):
                graph[imp.importer].add(target)
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle of ``graph`` as ``[m0, m1, ..., m0]``, or None (iterative depth-first)."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    for start in sorted(graph):
        if state.get(start):
            continue
        path, stack = [start], [iter(sorted(graph[start]))]
        state[start] = 1
        while stack:
            nxt = next(stack[-1], None)
            if nxt is None:
                state[path.pop()] = 2
                stack.pop()
            elif state.get(nxt) == 1:
                return path[path.index(nxt):] + [nxt]
            elif not state.get(nxt):
                state[nxt] = 1
                path.append(nxt)
                stack.append(iter(sorted(graph.get(nxt, ()))))
    return None


def unexplained_function_imports(imports: list[Import]) -> list[str]:
    """``module:line imports target`` for each import inside a function that is neither of
    an optional dependency nor explained by a comment."""
    return [f"{i.importer}:{i.line} imports {i.target}" for i in imports
            if i.in_function and not i.explained
            and i.target.split(".")[0] not in OPTIONAL_MODULES]


# ----------------------------------------------------------------------------- the package


@pytest.fixture(scope="module")
def package():
    names = set(module_names(PACKAGE_ROOT, "graspformer_jax"))
    imports = scan_imports(PACKAGE_ROOT, "graspformer_jax")
    return names, imports, import_graph(imports, names)


def test_the_package_has_no_import_cycle(package):
    _, _, graph = package
    cycle = find_cycle(graph)
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_only_studies_imports_studies(package):
    _, imports, _ = package
    studies = "graspformer_jax.studies"
    outside = sorted({f"{i.importer}:{i.line}" for i in imports
                      if (i.target == studies or i.target.startswith(studies + "."))
                      and not (i.importer == studies or i.importer.startswith(studies + "."))})
    assert not outside, f"imported from below the study layer: {outside}"


def imports_into(imports: list[Import], importer_room: str, rooms) -> list[str]:
    """``module:line imports target`` for each import (module- or function-level) from
    ``importer_room`` (a dotted package) into any of ``rooms``."""
    def inside(name, room):
        return name == room or name.startswith(room + ".")
    return sorted(f"{i.importer}:{i.line} imports {i.target}" for i in imports
                  if inside(i.importer, importer_room)
                  and any(inside(i.target, room) for room in rooms))


def test_evaluation_imports_nothing_from_inference_or_studies(package):
    """Evaluation (decoding and its settings, metrics, reports) sits below inference: the
    predictors, the runtimes and the service use it, never the other way."""
    _, imports, _ = package
    bad = imports_into(imports, "graspformer_jax.evaluation",
                       ("graspformer_jax.inference", "graspformer_jax.studies"))
    assert not bad, "evaluation/ imports from above it: " + "; ".join(bad)


def test_studies_is_above_training_evaluation_and_inference(package):
    names, _, graph = package
    below = ("graspformer_jax.training", "graspformer_jax.evaluation",
             "graspformer_jax.inference")
    studies = {n for n in names if n.startswith("graspformer_jax.studies")}
    reached = {t for n in studies for t in graph[n]}
    for layer in below:
        assert any(t == layer or t.startswith(layer + ".") for t in reached), layer


def loaded_at_import(imports: list[Import], start: str, known: set[str]) -> set[str]:
    """Every module, in the package or outside it, that importing ``start`` loads: the closure
    over module-level imports (function-level ones run only when called)."""
    top = [i for i in imports if not i.in_function]
    graph = import_graph(top, known)
    outside: dict[str, set[str]] = {}
    for i in top:
        if i.target not in known:
            outside.setdefault(i.importer, set()).add(i.target.split(".")[0])
    seen, todo = set(), [start]
    while todo:
        module = todo.pop()
        if module not in seen:
            seen.add(module)
            todo.extend(graph.get(module, ()))
    return seen | {m for module in seen for m in outside.get(module, ())}


def test_the_host_decoding_imports_no_jax(package):
    """``evaluation.decode`` (NMS, ranking, DecodeSettings) runs in the onnx runtime's process,
    which has no JAX: nothing it loads at import imports jax or flax."""
    names, imports, _ = package
    loaded = loaded_at_import(imports, "graspformer_jax.evaluation.decode", names)
    assert "graspformer_jax.geometry" in loaded and "numpy" in loaded  # the walk works
    assert not loaded & {"jax", "jaxlib", "flax", "optax"}, sorted(loaded)


def test_function_level_imports_are_optional_or_explained(package):
    _, imports, _ = package
    bad = unexplained_function_imports(imports)
    assert not bad, ("imports inside functions without a reason (an optional dependency, "
                     "or a comment saying why, e.g. a measured start-up cost): " + "; ".join(bad))


# ----------------------------------------------------------------------------- the checker


def _write(root: Path, files: dict[str, str]) -> None:
    for name, text in files.items():
        path = root / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)


def test_a_synthetic_cycle_is_found_through_every_import_form(tmp_path):
    """a -> pkg.b (``from . import``), b -> pkg.sub.c (relative ``from .sub.c import``),
    c -> a (a function-level ``from pkg import a``): one cycle, named module by module."""
    root = tmp_path / "pkg"
    _write(root, {"__init__.py": "",
                  "a.py": "from . import b\n",
                  "b.py": "from .sub.c import thing\n",
                  "sub/__init__.py": "",
                  "sub/c.py": "def f():\n    from pkg import a\n    return a\nthing = 1\n",
                  "d.py": "import pkg.a\n"})
    imports = scan_imports(root, "pkg")
    graph = import_graph(imports, set(module_names(root, "pkg")))
    assert graph["pkg.a"] == {"pkg.b"} and graph["pkg.b"] == {"pkg.sub.c", "pkg.sub"}
    assert graph["pkg.d"] == {"pkg.a"}  # pkg/__init__ encloses d: no edge to it
    cycle = find_cycle(graph)
    assert cycle is not None and cycle[0] == cycle[-1]
    assert set(cycle) == {"pkg.a", "pkg.b", "pkg.sub.c"}
    assert unexplained_function_imports(imports) == ["pkg.sub.c:2 imports pkg.a"]


def test_an_upward_import_is_found_at_module_and_function_level(tmp_path):
    """The room rule's checker names both an import at the top and one inside a function."""
    root = tmp_path / "pkg"
    _write(root, {"__init__.py": "", "low/__init__.py": "", "high/__init__.py": "",
                  "high/api.py": "X = 1\n",
                  "low/a.py": "from pkg.high.api import X\n",
                  "low/b.py": "def f():\n    from pkg.high import api  # lazy\n    return api\n"})
    imports = scan_imports(root, "pkg")
    assert imports_into(imports, "pkg.low", ("pkg.high",)) == [
        "pkg.low.a:1 imports pkg.high.api", "pkg.low.b:2 imports pkg.high.api"]
    assert imports_into(imports, "pkg.high", ("pkg.low",)) == []


def test_a_package_init_counts_as_imported_and_a_dag_passes(tmp_path):
    """``import pkg.sub.c`` from outside ``pkg.sub`` runs ``pkg/sub/__init__``: a cycle through
    an ``__init__`` counts; without the back edge the graph has none. A commented or optional
    function-level import passes."""
    root = tmp_path / "pkg"
    _write(root, {"__init__.py": "",
                  "sub/__init__.py": "from pkg import top\n",
                  "sub/c.py": "X = 1\n",
                  "top.py": "def f():\n    import torch  # optional\n    import json\n"
                            "    # measured: 0.4 s at start-up\n    import pkg.sub.c\n"})
    names = set(module_names(root, "pkg"))
    imports = scan_imports(root, "pkg")
    assert find_cycle(import_graph(imports, names)) in (
        ["pkg.sub", "pkg.top", "pkg.sub"], ["pkg.top", "pkg.sub", "pkg.top"])
    assert unexplained_function_imports(imports) == ["pkg.top:3 imports json"]
    (root / "sub" / "__init__.py").write_text("")
    assert find_cycle(import_graph(scan_imports(root, "pkg"), names)) is None
