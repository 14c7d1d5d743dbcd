"""How the package is laid out: imports that run one way, one writer of the model's attributes, ruff's own layout."""

from __future__ import annotations

import ast
import io
import re
import tokenize
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "sb3_speq"
SPEQ_DIR = PACKAGE / "speq"
COMMON_DIR = PACKAGE / "common"


def runtime_imports(path: Path) -> set[str]:
    """The ``sb3_speq`` modules that ``path`` imports when it runs (``if TYPE_CHECKING:`` blocks left out)."""
    tree = ast.parse(path.read_text())
    type_only = {
        id(node)
        for block in ast.walk(tree)
        if isinstance(block, ast.If) and ast.unparse(block.test) in ("TYPE_CHECKING", "typing.TYPE_CHECKING")
        for node in ast.walk(block)
    }
    names: set[str] = set()
    for node in ast.walk(tree):
        if id(node) in type_only:
            continue
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("sb3_speq"):
            for alias in node.names:  # "from sb3_speq.speq import losses" imports a module
                module = f"{node.module}.{alias.name}"
                names.add(module if (PACKAGE.parent / (module.replace(".", "/") + ".py")).exists() else node.module)
        elif isinstance(node, ast.Import):
            names |= {alias.name for alias in node.names if alias.name.startswith("sb3_speq")}
    return names


def module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def test_the_algorithm_s_modules_import_each_other_one_way() -> None:
    paths = [*SPEQ_DIR.glob("*.py"), *COMMON_DIR.glob("*.py")]
    graph = {module_name(path): runtime_imports(path) for path in paths if path.name != "__init__.py"}
    graph = {module: {m for m in imports if m in graph} for module, imports in graph.items()}
    order: list[str] = []
    while graph:  # peel the modules that import nothing left; a circle never peels
        leaves = sorted(module for module, imports in graph.items() if not imports - set(order))
        assert leaves, f"import circle among {sorted(graph)}"
        order += leaves
        for leaf in leaves:
            del graph[leaf]
    assert order.index("sb3_speq.speq.speq") == len(order) - 1, order


def test_only_the_algorithm_writes_the_model_s_attributes() -> None:
    """A phase, its stop rule and its schedule return what they computed; the model keeps the counters."""
    writes = []
    for path in [*SPEQ_DIR.glob("*.py"), *COMMON_DIR.glob("*.py")]:
        if path.name == "speq.py":
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            targets = node.targets if isinstance(node, ast.Assign) else [getattr(node, "target", None)]
            if not isinstance(node, ast.Assign | ast.AugAssign | ast.AnnAssign):
                continue
            for target in targets:
                for part in ast.walk(target) if target is not None else ():
                    if isinstance(part, ast.Attribute) and ast.unparse(part.value) in ("model", "self.model"):
                        writes.append(f"{path.name}:{node.lineno}: {ast.unparse(part)}")
    assert writes == []


def test_no_code_is_packed_behind_fmt_skip() -> None:
    # every Python file of the repository is laid out by ruff format: no comment switches it off
    root = PACKAGE.parent
    files = [p for folder in ("sb3_speq", "benchmarks", "examples", "tests") for p in (root / folder).rglob("*.py")]
    marked = []
    for path in files:
        for token in tokenize.generate_tokens(io.StringIO(path.read_text()).readline):
            if token.type == tokenize.COMMENT and re.search(r"fmt:\s*(skip|off)", token.string):
                marked.append(f"{path.relative_to(root)}:{token.start[0]}")
    assert len(files) > 50
    assert marked == []


#: the files that make a phase: they know the networks, the buffer and the phase's settings, not the algorithm class
PHASE_FILES = (COMMON_DIR / "phase.py", COMMON_DIR / "early_stopping.py", SPEQ_DIR / "losses.py")


def test_the_phase_knows_the_networks_not_the_algorithm_class() -> None:
    for path in PHASE_FILES:
        tree = ast.parse(path.read_text())
        imported = {node.module for node in ast.walk(tree) if isinstance(node, ast.ImportFrom)}
        assert not imported & {"sb3_speq.speq.speq", "sb3_speq.common.stabilization"}, path  # not even for type hints
    reads = {attr for path in PHASE_FILES for attr in re.findall(r"\bmodel\.(\w+)", path.read_text())}
    assert len(reads) <= 12, sorted(reads)


def test_the_shared_phase_machinery_imports_no_algorithm() -> None:
    # SPEQ and SPEQCrossQ both build on sb3_speq.common; it imports neither, not even for type hints
    for path in COMMON_DIR.glob("*.py"):
        tree = ast.parse(path.read_text())
        imported = {node.module or "" for node in ast.walk(tree) if isinstance(node, ast.ImportFrom)}
        imported |= {alias.name for node in ast.walk(tree) if isinstance(node, ast.Import) for alias in node.names}
        assert not [m for m in imported if m.startswith(("sb3_speq.speq", "sb3_speq.crossq"))], path.name


def test_no_function_body_is_over_40_lines() -> None:
    # SPEQ.__init__ passes SB3's arguments through one by one, as SB3's algorithms do
    long = []
    for path in PACKAGE.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef) and node.end_lineno is not None:
                lines = node.end_lineno - node.body[0].lineno + 1
                if lines > 40 and (path.name, node.name) != ("speq.py", "__init__"):
                    long.append(f"{path.relative_to(PACKAGE)}:{node.name} ({lines} lines)")
    assert long == []


def test_benchmarks_are_small_and_import_only_public_names() -> None:
    root = PACKAGE.parent / "benchmarks"
    files = list(root.rglob("*.py"))
    assert len(files) > 10
    for path in files:
        assert len(path.read_text().splitlines()) <= 500, path
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("sb3_speq"):
                names = [*node.module.split("."), *(alias.name for alias in node.names)]
                assert not any(name.startswith("_") for name in names), f"{path.name}: {ast.unparse(node)}"
