"""The documentation site: every public module has an API page, and `mkdocs build --strict` passes.

Public modules are the `.py` files under `kbjax/` with no `_`-prefixed part, outside `kbjax/cli`;
their public names are the functions and classes they define (and the public methods of those
classes) whose names do not start with `_`, or the module's `__all__` if it has one. Both are
read from the source with `ast`, so this needs neither mkdocs nor the optional imports of the
modules.
"""

import ast
import importlib.util
import pathlib
import re
import subprocess
import sys
import zlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
DIRECTIVE = re.compile(r"^:::\s*(\S+)[ \t]*\n((?:[ \t]+\S.*\n?)*)", re.MULTILINE)
MEMBERS = re.compile(r"^\s*members:\s*(.*?)\s*$", re.MULTILINE)


def public_modules():
    """`{dotted name: path}` of kbjax's public modules (packages by their `__init__.py`)."""
    modules = {}
    for path in sorted((ROOT / "kbjax").rglob("*.py")):
        parts = path.relative_to(ROOT).with_suffix("").parts
        if parts[-1] == "__init__":
            parts = parts[:-1]
        if parts[:2] == ("kbjax", "cli") or any(p.startswith("_") for p in parts):
            continue
        modules[".".join(parts)] = path
    return modules


def _is_public(name):
    return not name.startswith("_")


def public_names(path):
    """Dotted names, relative to the module, of the public functions and classes that `path`
    defines and of those classes' public methods; of those, only the ones `__all__` lists if it
    is given (names a package's `__all__` re-exports are documented where they are defined)."""
    tree = ast.parse(path.read_text())
    exported = None
    for node in tree.body:
        targets = node.targets if isinstance(node, ast.Assign) else []
        if any(isinstance(t, ast.Name) and t.id == "__all__" for t in targets):
            try:
                exported = set(ast.literal_eval(node.value))
            except ValueError:  # built from other names (a lazy package's re-exports): its own definitions count
                pass
    names = []
    for node in tree.body:
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef) and _is_public(node.name):
            names.append(node.name)
        elif isinstance(node, ast.ClassDef) and _is_public(node.name):
            names.append(node.name)
            names += [f"{node.name}.{m.name}" for m in node.body
                      if isinstance(m, ast.FunctionDef | ast.AsyncFunctionDef) and _is_public(m.name)]
    return [n for n in names if exported is None or n.split(".")[0] in exported]


def directives():
    """`{module: its `members` option or None}` of every `::: module` line under docs/."""
    found = {}
    for page in sorted(DOCS.rglob("*.md")):
        for match in DIRECTIVE.finditer(page.read_text()):
            members = MEMBERS.search(match.group(2))
            found[match.group(1)] = None if members is None else members.group(1)
    return found


def listed_members(option):
    """The names a `members` option lets through: all (None, `true`), none (`false`), or a list."""
    if option is None or option == "true":
        return None
    if option == "false":
        return set()
    return {name.strip().strip("'\"") for name in option.strip("[]").split(",") if name.strip()}


def test_every_public_module_has_an_api_page():
    modules, refs = public_modules(), directives()
    missing = sorted(set(modules) - set(refs))
    assert not missing, f"public modules without a `::: module` directive under docs/: {missing}"
    unknown = sorted(set(refs) - set(modules))
    assert not unknown, f"`:::` directives for modules that do not exist (or are private): {unknown}"


def test_no_directive_hides_a_public_function_or_class():
    hidden = []
    for module, option in directives().items():
        listed = listed_members(option)
        if listed is None or module not in public_modules():
            continue
        top = {name.split(".")[0] for name in public_names(public_modules()[module])}
        hidden += [f"{module}.{name}" for name in sorted(top - listed)]
    assert not hidden, f"public names left out by a directive's `members` option: {hidden}"


def test_public_names_are_found():
    names = public_names(ROOT / "kbjax" / "mpc" / "condense.py")
    assert {"QP", "QP.packed", "condense", "soften"} <= set(names)
    assert not [n for n in names if n.split(".")[-1].startswith("_")]


def _inventory(path):
    """The object names of a Sphinx inventory (`objects.inv`, version 2) such as mkdocstrings writes."""
    data = path.read_bytes()
    header_end = 0
    for _ in range(4):
        header_end = data.index(b"\n", header_end) + 1
    body = zlib.decompress(data[header_end:]).decode()
    return {line.split(" ", 1)[0] for line in body.splitlines() if line}


DOCS_PACKAGES = ["mkdocs", "material", "mkdocstrings", "mkdocstrings_handlers.python", "mkdocs_jupyter"]


@pytest.mark.slow
@pytest.mark.skipif(any(importlib.util.find_spec(p.split(".")[0]) is None for p in DOCS_PACKAGES),
                    reason='the docs extra is not installed (pip install -e ".[docs]")')
def test_mkdocs_build_strict_renders_every_public_name(tmp_path):
    site = tmp_path / "site"
    run = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(site)],
                         cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, f"mkdocs build --strict failed:\n{run.stdout}\n{run.stderr}"
    rendered = _inventory(site / "objects.inv")
    absent = [f"{module}.{name}" for module, path in public_modules().items() for name in public_names(path)
              if f"{module}.{name}" not in rendered]
    assert not absent, f"public names missing from the built API reference: {absent}"
    for page in ["getting-started", "concepts", "cli", "own-system", "notebooks/03_kbmpc_parking"]:
        assert (site / page / "index.html").is_file(), f"page {page} was not built"
