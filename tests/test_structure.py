"""The library's structure, read from its source with `ast` (nothing of kbjax is imported):

(a) no import cycle among kbjax's modules;
(b) no module outside the studies imports a study;
(c) no private name (`_x`) imported from another module, nor read off an imported module (`m._x`);
(d) no public function or method of the library with more than `MAX_PARAMETERS` parameters;
(e) every public module has `__all__`;
and the tests' own rule: no test module imports another test module or `conftest` (they share
through `tests/helpers.py` and the fixtures of `conftest.py`).

What counts:
- Imports are resolved to kbjax's modules (`from . import x` of a submodule is an import of the
  submodule; `from .a import b` of a name is an import of `a`). Imports under
  `if TYPE_CHECKING:` never run and count for none of the checks.
- Cycles (a) are among module-level imports only: an import inside a function runs when the
  function is called, after every module has loaded, which is the accepted way to defer a heavy
  or optional dependency. Every other check counts function-level imports too: a library
  function that imports a study still makes the library depend on the study.
- Studies (b) are the modules under `kbjax/studies/`, and, until issue 18's move lands, the study
  modules still at their old places (`LEGACY_STUDIES`). `kbjax/cli/` may import studies: the CLI
  is the edge that runs them. A study may import a study.
- Parameters (d): positional, keyword-only, `*args` and `**kwargs` (one each); `self`/`cls` of a
  method do not count. Public: a module-level function or a method of a module-level class, none
  of whose names (module path, class, function) starts with `_`; of the special methods only
  `__call__` counts. A constructor (`__init__`) does not: a class is where parameters are grouped
  (a dataclass's generated `__init__` is not in the source either). `kbjax/cli/` and the studies
  are not the library's API and are not checked.
- Public modules (e): every module none of whose path components starts with `_` (a package's
  `__init__.py` is the package, so it is public), except `__main__.py` and `kbjax/cli/` (the
  command line is a program, not an import API).
"""

import ast
import textwrap
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = "kbjax"
MAX_PARAMETERS = 8
STUDIES = "studies"
EDGE = "cli"
LEGACY_STUDIES = frozenset({
    "adapt_study", "openloop", "plots", "reproduce", "robustness", "tracking_study", "montecarlo.study",
    "planning.plot",
})


@dataclass(frozen=True)
class Import:
    """One import in `importer` of the kbjax module `target` (`name`: the name taken from it,
    or None where the module itself is bound), at `line`; `module_level`: runs at import time."""

    importer: str
    target: str
    name: str | None
    line: int
    module_level: bool


def module_names(root: Path, package: str) -> dict[str, Path]:
    """Every module of `root/package` by dotted name (a package by its own name)."""
    names = {}
    for path in sorted((root / package).rglob("*.py")):
        parts = path.relative_to(root).with_suffix("").parts
        if parts[-1] == "__init__":
            parts = parts[:-1]
        names[".".join(parts)] = path
    return names


def _is_type_checking(node: ast.If) -> bool:
    test = node.test
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _walk_imports(tree: ast.Module):
    """`(node, module_level)` of every import that runs, skipping `if TYPE_CHECKING:` blocks."""
    stack = [(node, True) for node in reversed(tree.body)]
    while stack:
        node, module_level = stack.pop()
        if isinstance(node, ast.Import | ast.ImportFrom):
            yield node, module_level
            continue
        if isinstance(node, ast.If) and _is_type_checking(node):
            children = node.orelse
        else:
            children = list(ast.iter_child_nodes(node))
        inner = module_level and not isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.Lambda)
        stack.extend((child, inner) for child in reversed(children))


def _base(module: str, is_package: bool, node: ast.ImportFrom) -> str:
    if node.level == 0:
        return node.module or ""
    parts = module.split(".") if is_package else module.split(".")[:-1]
    parts = parts[: len(parts) - (node.level - 1)]
    return ".".join([*parts, *([node.module] if node.module else [])])


def imports_of(root: Path, package: str) -> list[Import]:
    """Every import of a kbjax module by a kbjax module."""
    modules = module_names(root, package)
    found = []
    for module, path in modules.items():
        tree = ast.parse(path.read_text(), filename=str(path))
        for node, module_level in _walk_imports(tree):
            if isinstance(node, ast.Import):
                for alias in node.names:
                    if alias.name in modules:
                        found.append(Import(module, alias.name, None, node.lineno, module_level))
                continue
            base = _base(module, path.name == "__init__.py", node)
            for alias in node.names:
                if f"{base}.{alias.name}" in modules:
                    found.append(Import(module, f"{base}.{alias.name}", None, node.lineno, module_level))
                elif base in modules:
                    found.append(Import(module, base, alias.name, node.lineno, module_level))
    return found


def import_cycles(root: Path, package: str) -> list[list[str]]:
    """The cycles of module-level imports: each strongly connected component of more than one
    module (or a module importing itself), sorted."""
    graph: dict[str, set[str]] = {module: set() for module in module_names(root, package)}
    for imp in imports_of(root, package):
        if imp.module_level:
            graph[imp.importer].add(imp.target)
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on_stack: list[str] = []
    components = []

    def visit(v: str) -> None:  # Tarjan's algorithm
        index[v] = low[v] = len(index)
        on_stack.append(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = on_stack.pop()
                component.append(w)
                if w == v:
                    break
            if len(component) > 1 or v in graph[v]:
                components.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return sorted(components)


def _under(module: str, package: str, sub: str) -> bool:
    return module == f"{package}.{sub}" or module.startswith(f"{package}.{sub}.")


def is_study(module: str, package: str) -> bool:
    return _under(module, package, STUDIES) or module.removeprefix(f"{package}.") in LEGACY_STUDIES


def study_imports(root: Path, package: str) -> list[str]:
    """`importer:line -> study` for each import of a study by a module that is neither a study
    nor the CLI."""
    return sorted(
        f"{imp.importer}:{imp.line} -> {imp.target}"
        for imp in imports_of(root, package)
        if is_study(imp.target, package) and not is_study(imp.importer, package)
        and not _under(imp.importer, package, EDGE))


def _private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def private_imports(root: Path, package: str) -> list[str]:
    """`importer:line: target.name` for each private name imported from, or read as an attribute
    of, another kbjax module."""
    modules = module_names(root, package)
    imports = imports_of(root, package)
    found = {f"{imp.importer}:{imp.line}: {imp.target}.{imp.name}"
             for imp in imports if imp.name is not None and _private(imp.name) and imp.target != imp.importer}
    for module, path in modules.items():
        tree = ast.parse(path.read_text(), filename=str(path))
        bound = {}  # local name -> the kbjax module it is bound to
        for node, _ in _walk_imports(tree):
            if isinstance(node, ast.Import):
                for alias in node.names:
                    if alias.name in modules:
                        bound[alias.asname or alias.name.split(".")[0]] = alias.asname and alias.name
            else:
                base = _base(module, path.name == "__init__.py", node)
                for alias in node.names:
                    if f"{base}.{alias.name}" in modules:
                        bound[alias.asname or alias.name] = f"{base}.{alias.name}"
        for node in ast.walk(tree):
            if not (isinstance(node, ast.Attribute) and _private(node.attr)):
                continue
            target = _dotted(node.value, bound)
            if target in modules and target != module:
                found.add(f"{module}:{node.lineno}: {target}.{node.attr}")
    return sorted(found)


def _dotted(node: ast.expr, bound: dict[str, str | None]) -> str | None:
    """The kbjax module an expression `m` or `pkg.sub.m` names, through the bindings `bound`
    (a plain `import pkg.sub` binds `pkg`: then the attribute chain spells the module)."""
    chain = []
    while isinstance(node, ast.Attribute):
        chain.append(node.attr)
        node = node.value
    if not isinstance(node, ast.Name) or node.id not in bound:
        return None
    head = bound[node.id] or node.id
    return ".".join([head, *reversed(chain)])


def _public_module(module: str, package: str) -> bool:
    return not any(part.startswith("_") for part in module.split("."))


def _count(args: ast.arguments, method: bool) -> int:
    n = len(args.posonlyargs) + len(args.args) + len(args.kwonlyargs)
    n += (args.vararg is not None) + (args.kwarg is not None)
    return n - 1 if method and (args.posonlyargs or args.args) else n


def _is_staticmethod(node: ast.FunctionDef) -> bool:
    return any(isinstance(d, ast.Name) and d.id == "staticmethod" for d in node.decorator_list)


def _public_function(name: str) -> bool:
    return not name.startswith("_") or name == "__call__"


def long_signatures(root: Path, package: str, limit: int = MAX_PARAMETERS) -> list[str]:
    """`module.qualname (n)` for each public library function or method with more than `limit`
    parameters (see the module docstring for what counts)."""
    found = []
    for module, path in module_names(root, package).items():
        if not _public_module(module, package) or is_study(module, package) or _under(module, package, EDGE):
            continue
        tree = ast.parse(path.read_text(), filename=str(path))
        for node in tree.body:
            functions = [(node.name, node, False)] if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef) else []
            if isinstance(node, ast.ClassDef) and not node.name.startswith("_"):
                functions = [(f"{node.name}.{f.name}", f, not _is_staticmethod(f)) for f in node.body
                             if isinstance(f, ast.FunctionDef | ast.AsyncFunctionDef)]
            for qualname, f, method in functions:
                n = _count(f.args, method)
                if _public_function(f.name) and n > limit:
                    found.append(f"{module}.{qualname} ({n})")
    return sorted(found)


def _defines_all(tree: ast.Module) -> bool:
    for node in tree.body:
        targets = node.targets if isinstance(node, ast.Assign) else [node.target] if isinstance(
            node, ast.AnnAssign | ast.AugAssign) else []
        if any(isinstance(t, ast.Name) and t.id == "__all__" for t in targets):
            return True
    return False


def modules_without_all(root: Path, package: str) -> list[str]:
    """The public modules (see the module docstring) that do not assign `__all__`."""
    return sorted(
        module for module, path in module_names(root, package).items()
        if _public_module(module, package) and path.name != "__main__.py" and not _under(module, package, EDGE)
        and not _defines_all(ast.parse(path.read_text(), filename=str(path))))


def imports_between_tests(directory: Path) -> list[str]:
    """`file:line -> module` for each import of a test module or `conftest` by a module of
    `directory` (a flat folder of tests, as pytest's default import mode puts it on the path)."""
    local = {path.stem for path in directory.glob("*.py")}
    found = []
    for path in sorted(directory.glob("*.py")):
        for node, _ in _walk_imports(ast.parse(path.read_text(), filename=str(path))):
            names = [alias.name for alias in node.names] if isinstance(node, ast.Import) else [node.module or ""]
            found += [f"{path.name}:{node.lineno} -> {name}" for name in names
                      if name in local and (name.startswith("test_") or name == "conftest")]
    return found


# --- the checks on kbjax ---


def test_no_import_cycle():
    cycles = import_cycles(ROOT, PACKAGE)
    assert not cycles, "module-level import cycles:\n" + "\n".join(" <-> ".join(c) for c in cycles)


def test_no_library_module_imports_a_study():
    found = study_imports(ROOT, PACKAGE)
    assert not found, "library modules that import a study:\n" + "\n".join(found)


def test_no_private_name_crosses_a_module():
    found = private_imports(ROOT, PACKAGE)
    assert not found, "private names used outside their module:\n" + "\n".join(found)


def test_no_public_function_has_more_than_8_parameters():
    found = long_signatures(ROOT, PACKAGE)
    assert not found, f"public functions with more than {MAX_PARAMETERS} parameters:\n" + "\n".join(found)


def test_every_public_module_has_all():
    found = modules_without_all(ROOT, PACKAGE)
    assert not found, "public modules without __all__:\n" + "\n".join(found)


def test_no_test_module_imports_another():
    found = imports_between_tests(ROOT / "tests")
    assert not found, "test modules that import another test module:\n" + "\n".join(found)


# --- each check can fail: a tiny package with one violation of each kind ---

SYNTHETIC = {
    "__init__.py": "__all__ = []\n",
    "a.py": """
        from . import b
        from .c import _hidden
        from .studies import tables
        __all__ = ["f"]

        def f(p1, p2, p3, p4, p5, p6, p7, p8, *args, **kwargs):
            return b.g() + b._inner()
    """,
    "b.py": """
        from typing import TYPE_CHECKING

        import pkg.c

        if TYPE_CHECKING:
            from . import d
        __all__ = ["g"]

        def g():
            from . import a
            return pkg.c._secret

        class Fine:
            def method(self, p1, p2, p3, p4, p5, p6, p7, p8):
                pass

            @staticmethod
            def static(p1, p2, p3, p4, p5, p6, p7, p8, p9):
                pass

            def _private(self, p1, p2, p3, p4, p5, p6, p7, p8, p9):
                pass

            def __init__(self, p1, p2, p3, p4, p5, p6, p7, p8, p9):
                pass

            def __call__(self, p1, p2, p3, p4, p5, p6, p7, p8, p9):
                pass
    """,
    "c.py": """
        from . import d
        _hidden = _secret = 1
        __all__: list[str] = []
    """,
    "d.py": """
        from .c import _hidden as ok_is_no_excuse
        __all__ = []
    """,
    "_private.py": "from .studies import tables\n",
    "studies/__init__.py": "from . import tables\n__all__ = ['tables']\n",
    "studies/tables.py": "from ..b import g\n__all__ = []\n",
    "cli/__init__.py": "from ..studies import tables\n",
}


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    root = tmp_path_factory.mktemp("synthetic")
    for name, text in SYNTHETIC.items():
        path = root / "pkg" / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(textwrap.dedent(text))
    return root


def test_checker_finds_cycles(synthetic):
    # a <-> b through b's function-level import does not count; c <-> d at module level does;
    # b -> d only under TYPE_CHECKING does not count.
    assert import_cycles(synthetic, "pkg") == [["pkg.c", "pkg.d"]]


def test_checker_finds_study_imports(synthetic):
    assert study_imports(synthetic, "pkg") == ["pkg._private:1 -> pkg.studies.tables", "pkg.a:4 -> pkg.studies.tables"]


def test_checker_finds_private_names(synthetic):
    assert private_imports(synthetic, "pkg") == [
        "pkg.a:3: pkg.c._hidden", "pkg.a:8: pkg.b._inner", "pkg.b:12: pkg.c._secret", "pkg.d:2: pkg.c._hidden"]


def test_checker_finds_long_signatures(synthetic):
    assert long_signatures(synthetic, "pkg") == ["pkg.a.f (10)", "pkg.b.Fine.__call__ (9)", "pkg.b.Fine.static (9)"]


def test_checker_finds_modules_without_all(synthetic):
    assert modules_without_all(synthetic, "pkg") == []
    (synthetic / "pkg" / "e.py").write_text("x = 1\n")
    try:
        assert modules_without_all(synthetic, "pkg") == ["pkg.e"]
    finally:
        (synthetic / "pkg" / "e.py").unlink()


def test_checker_finds_imports_between_tests(tmp_path):
    (tmp_path / "helpers.py").write_text("X = 1\n")
    (tmp_path / "conftest.py").write_text("from helpers import X\n")
    (tmp_path / "test_a.py").write_text("import os\nfrom helpers import X\n\ndef test():\n    from test_b import Y\n")
    (tmp_path / "test_b.py").write_text("import conftest\nY = 2\n")
    assert imports_between_tests(tmp_path) == ["test_a.py:5 -> test_b", "test_b.py:1 -> conftest"]
