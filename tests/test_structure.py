"""Issue 20: the structure rules of docs/design.md hold — imports go one way, modules stay short."""
import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
LIT = ROOT / "lit"
MAX_LINES = 450


def _module_name(path: Path) -> str:
    parts = path.relative_to(LIT.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path, modules: set[str]) -> set[str]:
    """The lit modules ``path`` imports anywhere in it (function-level imports count: they are cycles too)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        names = []
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [node.module] + [f"{node.module}.{alias.name}" for alias in node.names]
        found |= {name for name in names if name in modules}
    return found - {"lit"}  # the package itself is the public facade over everything


def _graph() -> dict[str, set[str]]:
    paths = {_module_name(p): p for p in LIT.rglob("*.py")}
    return {name: _imports(path, set(paths)) - {name} for name, path in paths.items() if name != "lit"}


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(name: str) -> list[str] | None:
        state[name] = 1
        stack.append(name)
        for other in sorted(graph.get(name, ())):
            if other.startswith(name + "."):
                continue  # a package importing its own submodules
            if state.get(other) == 1:
                return stack[stack.index(other):] + [other]
            if other not in state and (found := visit(other)):
                return found
        stack.pop()
        state[name] = 2
        return None

    for name in sorted(graph):
        if name not in state and (found := visit(name)):
            return found
    return None


def test_no_import_cycle_between_lit_modules():
    graph = _graph()
    assert "lit.graph.channel_graph" in graph["lit.plan.explain"] and "lit.rules" in graph["lit.graph.channel_graph"]
    assert _cycle(graph) is None, " -> ".join(_cycle(graph))


def _design_layers() -> list[list[str]]:
    """docs/design.md's "Layers of the code" table, top first: per layer, the module names it lists."""
    text = (ROOT / "docs" / "design.md").read_text().split("## Layers of the code", 1)[1].split("\n## ", 1)[0]
    layers = []
    for row in text.splitlines():
        cells = row.split("|")
        if len(cells) < 4 or not cells[2].strip().startswith("`"):
            continue
        names = re.findall(r"`([\w/]+(?:\.py|/))`", cells[2])
        layers.append(["lit." + n.removesuffix(".py").removesuffix("/").replace("/", ".") for n in names])
    return layers


def _layer_of(module: str, layers: list[list[str]]) -> int | None:
    for index, names in enumerate(layers):
        if any(module == n or module.startswith(n + ".") or n.endswith(".__init__") and module == n[:-9]
               for n in names):
            return index
    return None


def test_imports_follow_the_layers_of_design_md():
    layers, graph = _design_layers(), _graph()
    assert len(layers) == 7 and "lit.graph" in layers[4]  # the table was found and read
    unlisted = sorted(m for m in graph if _layer_of(m, layers) is None)
    assert not unlisted, f"modules docs/design.md does not place: {unlisted}"
    upward = sorted(f"{m} -> {d}" for m, deps in graph.items() for d in deps
                    if _layer_of(d, layers) is not None and _layer_of(d, layers) < _layer_of(m, layers))
    assert not upward, f"imports against docs/design.md's layers: {upward}"


def test_the_library_never_imports_the_viewer_and_the_viewer_not_the_cli():
    for path in LIT.rglob("*.py"):
        if _module_name(path) != "lit.commands":
            assert "lit_app" not in path.read_text(), f"{path.relative_to(ROOT)} imports the viewer"
    for path in (ROOT / "lit_app").rglob("*.py"):
        text = path.read_text()
        assert "lit.commands" not in text and "lit.cli" not in text, f"{path.relative_to(ROOT)} imports the CLI"


def test_loading_does_not_depend_on_pruning():
    graph = _graph()
    for module in ("lit.formats.registry", "lit.formats.loaded", "lit.formats.torch_files", "lit.formats.onnx_files"):
        assert not {name for name in graph[module] if name.startswith(("lit.plan", "lit.apply", "lit.graph", "lit.onnx"))}


def test_the_onnx_graph_layer_is_below_everything_else_onnx():
    """lit.onnx.access reads files and imports no other LIT ONNX module; rewrites use only it and the file's inputs
    (lit.onnx.file_inputs, itself on access only), and ONNX Runtime through lit.onnx.runtime."""
    graph = _graph()
    assert not {name for name in graph["lit.onnx.access"] if name.startswith("lit.onnx")}
    assert {name for name in graph["lit.onnx.rewrites"] if name.startswith("lit.onnx")} <= {
        "lit.onnx.access", "lit.onnx.file_inputs", "lit.onnx.runtime"}
    assert {name for name in graph["lit.onnx.file_inputs"] if name.startswith("lit.onnx")} == {"lit.onnx.access"}


# modules a test drives through another door instead of importing them: the module, and the door
EXERCISED_THROUGH = {"lit.commands": "lit.cli.main (tests/test_cli.py and every CLI test)",
                     "lit.__main__": "python -m lit (tests/test_self_check.py, tests/test_cli.py)",
                     "lit.rules.__main__": "python -m lit.rules (tests/test_self_check.py)"}


def _tested_modules() -> set[str]:
    found = set()
    for path in (ROOT / "tests").glob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                found |= {alias.name for alias in node.names}
            elif isinstance(node, ast.ImportFrom) and node.module:
                found |= {node.module} | {f"{node.module}.{alias.name}" for alias in node.names}
    return found


def test_every_module_is_imported_by_a_test_of_its_own_behaviour():
    """Issue 37: every module of lit/ is named by a test (a package's __init__ that only documents it aside)."""
    modules = {name for name, path in {_module_name(p): p for p in LIT.rglob("*.py")}.items()
               if not (path.name == "__init__.py" and len(ast.parse(path.read_text()).body) <= 1)}
    untested = sorted(modules - _tested_modules() - set(EXERCISED_THROUGH) - {"lit"})
    assert not untested, f"modules no test imports: {untested}"


@pytest.mark.parametrize("path", sorted(LIT.rglob("*.py")), ids=lambda p: str(p.relative_to(LIT)))
def test_no_module_over_450_lines(path):
    assert len(path.read_text().splitlines()) <= MAX_LINES


def _third_party_imports(path: Path) -> set[str]:
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found |= {alias.name.split(".")[0] for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.add(node.module.split(".")[0])
    return found


def test_nothing_in_the_package_imports_ultralytics():
    """Ultralytics is AGPL-3.0: a test/bench extra only (README, "Ultralytics YOLO")."""
    paths = [*LIT.rglob("*.py"), *LIT.parent.joinpath("lit_app").rglob("*.py")]
    assert [p.name for p in paths if "ultralytics" in _third_party_imports(p)] == []


def test_no_module_changes_the_default_rule_table_at_import():
    """ONNX's own op classes go into a copy (lit.onnx.ops.onnx_rules), never into lit.rules.RULES."""
    import subprocess
    import sys

    code = ("from lit.rules import RULES; before = (set(RULES.modules), set(RULES.functions), set(RULES.methods)); "
            "import lit, lit.onnx.prune_file, lit.onnx.merge_file, lit.sparsity, lit.plan.explain; "
            "assert before == (set(RULES.modules), set(RULES.functions), set(RULES.methods))")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)


def test_every_broad_except_says_why():
    """``except Exception`` only where a caller's code or a library can raise anything: a comment says so."""
    unexplained = []
    for path in [*LIT.rglob("*.py"), *LIT.parent.joinpath("lit_app").rglob("*.py")]:
        lines = path.read_text().splitlines()
        for number, line in enumerate(lines):
            if "except Exception" in line and "#" not in line and "#" not in lines[number - 1]:
                unexplained.append(f"{path.name}:{number + 1}")
    assert unexplained == []
