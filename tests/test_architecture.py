"""The package's shape, checked on its source: no import cycle among its modules (imports inside
functions included), no function over 80 lines, no private name imported across modules, library
errors that name no command-line flag, and nothing that points outside the repository."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "posenoise"
REPO = PACKAGE.parent
MAX_FUNCTION_LINES = 80


def _module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {_module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def _imports(name: str, path: Path) -> list[tuple[str, str | None, int]]:
    """``(imported module, imported name or None, line)`` of every import statement, at any depth."""
    is_pkg = path.name == "__init__.py"
    out = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            out += [(a.name, None, node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                pkg = name.split(".") if is_pkg else name.split(".")[:-1]
                pkg = pkg[:len(pkg) - (node.level - 1)]
                base = ".".join(pkg + ([base] if base else []))
            for a in node.names:
                sub = f"{base}.{a.name}"
                out.append((sub, None, node.lineno) if sub in MODULES else (base, a.name, node.lineno))
    return out


def _graph() -> dict[str, set[str]]:
    graph: dict[str, set[str]] = {m: set() for m in MODULES}
    for name, path in MODULES.items():
        for target, _, _ in _imports(name, path):
            if target in MODULES and target != name:
                graph[name].add(target)
    return graph


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on, out, counter = {}, {}, [], set(), [], [0]

    def visit(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in graph:
        if v not in index:
            visit(v)
    return out


def test_the_cycle_finder_finds_a_cycle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


def test_no_import_cycle_among_the_package_modules():
    graph = _graph()
    assert len(graph) > 50 and sum(len(v) for v in graph.values()) > 100  # the walk sees the package
    assert _cycles(graph) == []


def test_no_function_over_80_lines():
    long = []
    for name, path in MODULES.items():
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                start = min([node.lineno] + [d.lineno for d in node.decorator_list])
                lines = node.end_lineno - start + 1
                if lines > MAX_FUNCTION_LINES:
                    long.append(f"{name}.{node.name}: {lines} lines")
    assert long == []


def test_no_private_name_is_imported_from_another_module():
    private = [f"{name}:{line} imports {target}.{what}" for name, path in MODULES.items()
               for target, what, line in _imports(name, path)
               if what and what.startswith("_") and not what.startswith("__") and target.startswith("posenoise")]
    assert private == []


def _raise_messages(path: Path) -> list[tuple[int, str]]:
    text = path.read_text(encoding="utf-8")
    return [(node.lineno, ast.get_source_segment(text, node)) for node in ast.walk(ast.parse(text))
            if isinstance(node, ast.Raise) and node.exc is not None]


def test_library_errors_name_no_command_line_flag():
    flagged = [f"{name}:{line}" for name, path in MODULES.items() if not name.startswith("posenoise.cli")
               for line, src in _raise_messages(path) if re.search(r"(?<![\w-])--[a-z]", src)]
    assert flagged == []


def test_the_cli_puts_the_flag_of_the_parameter_in_front():
    from posenoise.cli import error_line
    from posenoise.errors import PosenoiseError

    e = PosenoiseError("/x: no such directory; pass `scenes_dir` or `force`", param="tours_dir")
    assert error_line(e, {}) == "--tours /x: no such directory; pass --scenes or --force"
    assert error_line(e, {"tours_dir": "--train-tours"}).startswith("--train-tours /x")
    assert error_line(PosenoiseError("plain"), {}) == "plain"


def test_nothing_refers_to_the_design_notes_or_a_folder_beside_the_repository():
    pattern = re.compile("|".join(("ANCHORS" + r"\.md", "DESIGN" + r"\.md", "shared" + "/")))  # (not itself a hit)
    files = [p for d in ("posenoise", "tests", "docs") for p in (REPO / d).rglob("*")
             if p.suffix in (".py", ".md", ".yaml", ".txt", ".toml")]
    files += [REPO / "README.md", REPO / "Makefile", REPO / "pyproject.toml"]
    hits = [f"{p.relative_to(REPO)}:{k}" for p in files for k, line in enumerate(p.read_text().splitlines(), 1)
            if pattern.search(line)]
    assert hits == []


@pytest.mark.parametrize("layer, forbidden", [
    ("posenoise.emqa", ("posenoise.robustness", "posenoise.sim2real", "posenoise.cli")),
    ("posenoise.vo", ("posenoise.emqa", "posenoise.robustness", "posenoise.sim2real", "posenoise.cli")),
    ("posenoise.noise", ("posenoise.vo", "posenoise.emqa", "posenoise.robustness", "posenoise.sim2real", "posenoise.cli")),
    ("posenoise.datasets", ("posenoise.noise", "posenoise.vo", "posenoise.emqa", "posenoise.robustness",
                            "posenoise.sim2real", "posenoise.cli")),
    ("posenoise.robustness", ("posenoise.sim2real", "posenoise.cli")),
])
def test_lower_layers_never_import_higher_ones(layer, forbidden):
    graph = _graph()
    bad = [f"{m} -> {t}" for m, targets in graph.items() if m.startswith(layer) for t in targets
           if t.startswith(forbidden)]
    assert bad == []


_GLOBAL_SEEDING = {("torch", "manual_seed"), ("torch", "seed"), ("torch", "set_rng_state"),
                   ("torch.random", "manual_seed"), ("np.random", "seed"), ("numpy.random", "seed"), ("random", "seed")}


def _global_seeding_calls(source: str) -> list[int]:
    return [node.lineno for node in ast.walk(ast.parse(source))
            if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)
            and (ast.unparse(node.func.value), node.func.attr) in _GLOBAL_SEEDING]


def test_library_code_never_touches_global_random_state():
    assert _global_seeding_calls("import torch\ntorch.manual_seed(1)\nnp.random.seed(2)\n"
                                 "g = torch.Generator().manual_seed(3)\n") == [2, 3]
    hits = [f"{name}:{line}" for name, path in MODULES.items()
            for line in _global_seeding_calls(path.read_text(encoding="utf-8"))]
    assert hits == []
