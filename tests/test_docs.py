"""The documentation site: every public module has an API page, `mkdocs build --strict` passes,
and what `docs/gen_pages.py` fills in cannot drift: the home page lists the registered systems, the
navigation every notebook, and every number on the Results and Benchmarks pages is one of the JSON
file in `docs/results/` that its section names.

Public modules are the `.py` files under `kbjax/` with no `_`-prefixed part, outside `kbjax/cli`;
their public names are the functions and classes they define (and the public methods of those
classes) whose names do not start with `_`, or the module's `__all__` if it has one. Both are
read from the source with `ast`, so this needs neither mkdocs nor the optional imports of the
modules.
"""

import ast
import importlib.util
import json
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
    for page in ["getting-started", "concepts", "cli", "own-system", "results", "benchmarks",
                 *(f"notebooks/{p.stem}" for p in (ROOT / "notebooks").glob("*.ipynb"))]:
        assert (site / page / "index.html").is_file(), f"page {page} was not built"


# --- the pages docs/gen_pages.py fills in (mkdocs' hook): the registry, the notebooks, the results

def _gen_pages():
    spec = importlib.util.spec_from_file_location("gen_pages", DOCS / "gen_pages.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


NUMBER = re.compile(r"(?<![\w.])\d+(?:\.\d+)?(?:e-?\d+)?(?!\.?\w)")
MARKER_LINE = re.compile(r"^<!-- kbjax:(\S+)(?: (\S+))? -->$", re.MULTILINE)
RESULT_PAGES = ["results.md", "benchmarks.md"]
# The captions kbjax.studies.reproduce writes under its tables: the unit and the paper's eq. 14.
CAPTION_NUMBERS = {"1e-4", "14"}


def _json_numbers(path):
    """The numbers of a JSON file: its values (float) and the number tokens of its strings (text)."""
    values, tokens = [], set()

    def walk(node):
        if isinstance(node, dict):
            for key, value in node.items():
                tokens.update(NUMBER.findall(str(key)))
                walk(value)
        elif isinstance(node, list):
            for value in node:
                walk(value)
        elif isinstance(node, bool) or node is None:
            pass
        elif isinstance(node, int | float):
            values.append(float(node))
        else:
            tokens.update(NUMBER.findall(node))

    walk(json.loads(path.read_text()))
    return values, tokens


def untraceable(text, json_paths, allowed=frozenset()):
    """The number tokens of `text` that are neither in the strings of the JSON files `json_paths`
    nor one of their values printed to the token's digits (nor in `allowed`)."""
    values, tokens = [], set(allowed)
    for path in json_paths:
        v, t = _json_numbers(path)
        values += v
        tokens |= t
    printed = {}
    missing = []
    for token in NUMBER.findall(text):
        if token in tokens:
            continue
        if "e" in token:
            missing.append(token)
            continue
        digits = len(token.split(".")[1]) if "." in token else 0
        if digits not in printed:
            printed[digits] = {f"{v:.{digits}f}" for v in values}
        if token not in printed[digits]:
            missing.append(token)
    return missing


def test_every_number_on_the_results_pages_comes_from_the_json_file_its_section_names():
    gen = _gen_pages()
    for name in RESULT_PAGES:
        page = (DOCS / name).read_text()
        markers = MARKER_LINE.findall(page)
        assert markers, f"{name} names no results file"
        prose = MARKER_LINE.sub("", page)
        assert not NUMBER.findall(prose), f"{name}: numbers written by hand: {NUMBER.findall(prose)}"
        for kind, file in markers:
            path = DOCS / "results" / file
            assert path.is_file(), f"{name} names {file}, which is not in docs/results/"
            section = gen.render_page(f"<!-- kbjax:{kind} {file} -->")
            assert NUMBER.findall(section), f"{name}: the {file} section shows no numbers"
            missing = untraceable(section, [path], CAPTION_NUMBERS)
            assert not missing, f"{name}: numbers of the {file} section not in {file}: {missing}"


def test_every_results_file_is_shown_and_every_record_says_where_it_came_from():
    shown = {file for page in RESULT_PAGES for _, file in MARKER_LINE.findall((DOCS / page).read_text())}
    files = {p.name for p in (DOCS / "results").glob("*.json")}
    assert files == shown, f"results files on no page: {sorted(files - shown)}"
    for file in files:
        data = json.loads((DOCS / "results" / file).read_text())
        if "versions" in data:  # written by a kbjax command, which records the machine
            assert {"platform", "device"} <= set(data["versions"]), file
            continue
        for key in ("title", "command", "date", "machine", "source", "tables", "notes"):
            assert data.get(key) is not None, f"{file} has no {key}"
        assert re.fullmatch(r"\d{4}-\d{2}-\d{2}", data["date"]), f"{file}: date {data['date']!r}"


def test_the_traceability_check_can_fail(tmp_path):
    record = tmp_path / "r.json"
    record.write_text(json.dumps({"value": 0.012345, "note": "took 52.4 s on 2 cores"}))
    assert untraceable("0.0123 and 52.4 s, 2 cores, at 80.", [record]) == ["80"]
    assert untraceable("0.0124 and x0y0, float64, 0.5deg", [record]) == ["0.0124"]


def test_the_home_page_lists_every_registered_system(monkeypatch):
    from kbjax.systems import SYSTEMS, LinearSystem

    gen = _gen_pages()
    page = gen.render_page((DOCS / "index.md").read_text())
    for name, cls in SYSTEMS.items():
        assert f"`{name}` (`kbjax.systems.{cls.__name__}`)" in page, name
    assert "kbjax:systems" not in page
    monkeypatch.setitem(SYSTEMS, "linear", LinearSystem)
    assert "`linear` (`kbjax.systems.LinearSystem`)" in gen.render_page((DOCS / "index.md").read_text())


def test_the_navigation_lists_every_notebook(tmp_path):
    gen = _gen_pages()
    text = (ROOT / "mkdocs.yml").read_text()
    assert "  - docs/gen_pages.py" in text and re.search(r"^  - Notebooks: \[\]", text, re.MULTILINE)
    assert not re.search(r"notebooks/\S*\.ipynb", text), "mkdocs.yml names a notebook; the hook lists the folder"
    nav = gen.with_notebooks(["index.md", {"Notebooks": []}, {"Results": "results.md"}])
    listed = {path for entry in nav[1]["Notebooks"] for path in entry.values()}
    assert listed == {f"notebooks/{p.name}" for p in (ROOT / "notebooks").glob("*.ipynb")}
    assert {"Your own system": "notebooks/05_your_own_system.ipynb"} in nav[1]["Notebooks"]
    assert nav[0] == "index.md" and nav[2] == {"Results": "results.md"}
    extra = tmp_path / "99_new.ipynb"
    extra.write_text(json.dumps({"cells": [{"cell_type": "markdown", "source": ["# 99. A new one\n"]}]}))
    assert gen.notebook_nav(tmp_path) == [{"A new one": "notebooks/99_new.ipynb"}]


MEASUREMENT = re.compile(r"\d+(?:\.\d+)? ?(?:ms|s|MB|GB|%)\b|\d+(?:\.\d+)?x\b|times (?:faster|as fast)|episode-steps/s")


def test_the_changelog_is_one_line_per_change_without_measurements():
    lines = (ROOT / "CHANGELOG.md").read_text().splitlines()
    assert lines[0] == "# Changelog" and any(line.startswith("## ") for line in lines)
    for number, line in enumerate(lines, 1):
        assert not line.startswith("  "), f"CHANGELOG.md:{number}: a change continues on a second line"
        assert not MEASUREMENT.search(line), f"CHANGELOG.md:{number}: a measurement: {line}"
