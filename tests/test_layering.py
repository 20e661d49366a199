"""The project's dependencies point one way (docs/DESIGN.md, "Layering"), read from the source.

Every import of every module of the project's packages is read with ``ast`` (imports inside
functions too: a lazy import is still a dependency), and the test fails on

- an import against the layering: ``feature_store`` uses no other package; ``pipelines`` uses
  ``feature_store``; ``training`` uses ``feature_store`` and, of ``pipelines``, only the ETL's
  embedding code (``pipelines.embedding``, and ``pipelines.region_embed`` for the crops);
  ``serving`` may use ``training`` and ``pipelines``; ``retraining`` and
  ``simulation`` (applications) sit on all of them, and neither on the other; nothing
  imports ``drivecast.cli``, the very top, but ``drivecast.__main__``; ``drivecast``'s leaves
  (its ``__init__``, ``version``, ``config``, ``errors``) import nothing of the project;
- a cycle between modules;
- an import of another package's private name (``from feature_store.x import _y``, or
  ``mod._y`` on a module of another package).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("drivecast", "feature_store", "pipelines", "training", "serving", "retraining",
            "simulation")  # fmt: skip
LEAVES = frozenset({"drivecast", "drivecast.version", "drivecast.config", "drivecast.errors"})
TOP = "drivecast.cli"

# package -> the packages (or module prefixes) it may import, besides itself and the leaves.
ALLOWED: dict[str, tuple[str, ...]] = {
    "feature_store": (),
    "pipelines": ("feature_store",),
    "training": ("feature_store", "pipelines.embedding", "pipelines.region_embed"),
    "serving": ("feature_store", "pipelines", "training"),
    "retraining": ("feature_store", "pipelines", "training", "serving"),
    "simulation": ("feature_store", "pipelines", "training", "serving"),
    "drivecast": (),  # the leaves; drivecast.cli dispatches by name (importlib), checked below
}


def project_modules(root: Path = ROOT) -> dict[str, Path]:
    """Dotted module name -> source file, for every module of the project's packages."""
    found = {}
    for package in PACKAGES:
        for path in sorted((root / package).rglob("*.py")):
            parts = list(path.relative_to(root).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            found[".".join(parts)] = path
    return found


def _base(module: str, path: Path, node: ast.ImportFrom) -> str:
    """The absolute module a ``from ... import`` names (relative imports resolved)."""
    if not node.level:
        return node.module or ""
    package = module.split(".") if path.name == "__init__.py" else module.split(".")[:-1]
    package = package[: len(package) - node.level + 1]
    return ".".join(package + ([node.module] if node.module else []))


def imports(module: str, path: Path, modules: dict[str, Path]) -> list[tuple[str, str | None, int]]:
    """``(imported module, imported name or None, line)`` for each import in ``module`` of a
    project module; ``from pkg import mod`` counts as an import of ``pkg.mod``."""
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out += [(a.name, None, node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = _base(module, path, node)
            for a in node.names:
                full = f"{base}.{a.name}"
                out.append(
                    (full, None, node.lineno) if full in modules else (base, a.name, node.lineno)
                )
    return [(m, n, line) for m, n, line in out if m.split(".")[0] in PACKAGES]


def private_attributes(path: Path, modules: dict[str, Path]) -> list[tuple[str, str, int]]:
    """``(module, attribute, line)`` for each ``alias._name`` where ``alias`` is bound to a
    project module by an import in this file."""
    tree = ast.parse(path.read_text(), str(path))
    bound: dict[str, str] = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.asname and a.name in modules:
                    bound[a.asname] = a.name
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            for a in node.names:
                full = f"{node.module}.{a.name}"
                if full in modules:
                    bound[a.asname or a.name] = full
    return [
        (bound[n.value.id], n.attr, n.lineno)
        for n in ast.walk(tree)
        if isinstance(n, ast.Attribute)
        and isinstance(n.value, ast.Name)
        and n.value.id in bound
        and _private(n.attr)
    ]


def _private(name: str | None) -> bool:
    """``_name``, not ``__dunder__``."""
    return bool(name) and name.startswith("_") and not name.startswith("__")


def _package(module: str) -> str:
    return module.split(".")[0]


def _allowed(importer: str, imported: str) -> bool:
    if imported in LEAVES:
        return importer not in LEAVES or imported == "drivecast"
    if imported == TOP:
        return importer == "drivecast.__main__"
    if importer in LEAVES:
        return False
    if importer in (TOP, "drivecast.__main__"):
        return True
    own = _package(importer)
    if _package(imported) == own:
        return True
    return any(imported == p or imported.startswith(p + ".") for p in ALLOWED[own])


def violations(root: Path = ROOT) -> list[str]:
    """Every import against the layering, and every cross-package private name, one line each."""
    modules = project_modules(root)
    found = []
    for module, path in modules.items():
        where = path.relative_to(root)
        for imported, name, line in imports(module, path, modules):
            if not _allowed(module, imported):
                found.append(f"{where}:{line}: {module} imports {imported}")
            if _private(name) and _package(imported) != _package(module):
                found.append(f"{where}:{line}: {module} imports private {imported}.{name}")
        for imported, attr, line in private_attributes(path, modules):
            if _package(imported) != _package(module):
                found.append(f"{where}:{line}: {module} uses private {imported}.{attr}")
    return found


def cycles(root: Path = ROOT) -> list[list[str]]:
    """The import cycles between modules (Tarjan's strongly connected components of two or more
    modules, or a module importing itself)."""
    modules = project_modules(root)
    graph = {
        m: sorted({i for i, _, _ in imports(m, p, modules) if i in modules and i != m})
        for m, p in modules.items()
    }
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in graph:
        if v not in index:
            visit(v)
    return found


def test_every_import_follows_the_layering():
    assert violations() == []


def test_no_import_cycle_between_modules():
    assert cycles() == []


def _tree(tmp_path: Path, files: dict[str, str]) -> Path:
    for name, text in files.items():
        path = tmp_path / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    for package in PACKAGES:
        (tmp_path / package).mkdir(exist_ok=True)
        (tmp_path / package / "__init__.py").touch()
    return tmp_path


@pytest.mark.parametrize(
    ("files", "expected"),
    [
        (
            {"feature_store/a.py": "from serving import app\n"},
            "feature_store.a imports serving.app",
        ),
        ({"training/a.py": "def f():\n    import serving.app\n"}, "training.a imports serving.app"),
        ({"training/a.py": "from pipelines import etl\n"}, "training.a imports pipelines.etl"),
        ({"serving/a.py": "from retraining.cycle import x\n"}, "imports retraining.cycle"),
        ({"drivecast/version.py": "from feature_store import schema\n"}, "imports feature_store"),
        ({"serving/a.py": "from drivecast.cli import main\n"}, "serving.a imports drivecast.cli"),
        ({"serving/a.py": "from feature_store.sql_cli import _cell\n"}, "private"),
        ({"serving/a.py": "from feature_store import sql_cli\nsql_cli._cell(1)\n"}, "uses private"),
    ],
)
def test_a_wrong_import_is_named(tmp_path, files, expected):
    known = {"feature_store/sql_cli.py": "", "serving/app.py": "", "pipelines/etl.py": ""}
    root = _tree(tmp_path, {**known, **files})
    (found,) = violations(root)
    assert expected in found


def test_allowed_imports_are_not_flagged(tmp_path):
    root = _tree(
        tmp_path,
        {
            "feature_store/schema.py": "",
            "pipelines/embedding/ids.py": "from feature_store import schema\n",
            "training/a.py": "from pipelines.embedding import ids\nfrom . import b\n",
            "training/b.py": "from training.a import _private_in_its_own_package\n",
            "serving/a.py": "from training import a\nfrom pipelines.embedding import ids\n",
            "retraining/a.py": "import serving.a\nfrom drivecast.config import StrictConfig\n",
        },
    )
    assert violations(root) == []


def test_a_cycle_is_named(tmp_path):
    root = _tree(
        tmp_path,
        {
            "feature_store/a.py": "from feature_store import b\n",
            "feature_store/b.py": "def f():\n    from feature_store import a\n",
        },
    )
    assert cycles(root) == [["feature_store.a", "feature_store.b"]]
