"""The parts of the documentation that come from the repository itself, filled in by mkdocs (this
file is a hook of `mkdocs.yml`), so that they cannot drift from what they describe.

- The home page's list of shipped systems: `kbjax.systems.SYSTEMS`, each with the first line of
  its module's docstring (the `<!-- kbjax:systems -->` line of a page).
- The "Notebooks" section of the navigation: every `notebooks/*.ipynb`, titled by its first heading.
- The Results and Benchmarks pages: each line `<!-- kbjax:KIND FILE.json -->` of a page is replaced
  by the Markdown of `docs/results/FILE.json` rendered by `RENDERERS[KIND]`:
  `reproduce` (the `reproduce.json` that `kbjax reproduce` writes: Tables II and III, the errors by
  prediction length), `reproduce-time` (that file's stage times and machine), `record` (a measured
  record: title, command, date, machine, source, tables and notes).

Every number on those pages therefore comes from a JSON file the page names (`tests/test_docs.py`
checks it); a rerun of the command, its JSON copied to `docs/results/`, updates the page.
"""

import json
import re
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from kbjax.studies.report import table_head, table_row
from kbjax.studies.reproduce import summary_tables
from kbjax.systems import SYSTEMS

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "docs" / "results"
NOTEBOOKS = ROOT / "notebooks"
NOTEBOOKS_SECTION = "Notebooks"
MARKER = re.compile(r"^<!-- kbjax:(\S+)(?: (\S+))? -->$", re.MULTILINE)


def systems_list() -> str:
    """A Markdown list of the registered systems: `name` (`Class`): its module's first docstring line."""
    lines = []
    for name, cls in SYSTEMS.items():
        summary = (sys.modules[cls.__module__].__doc__ or "").strip().splitlines()[0]
        lines.append(f"- `{name}` (`kbjax.systems.{cls.__name__}`): {summary}")
    return "\n".join(lines)


def notebook_title(path: Path) -> str:
    """The first Markdown heading of the notebook at `path`, without its `#` and number (`1. `)."""
    for cell in json.loads(path.read_text())["cells"]:
        if cell["cell_type"] == "markdown":
            for line in "".join(cell["source"]).splitlines():
                if line.startswith("#"):
                    return re.sub(r"^#+\s*(\d+\.\s*)?", "", line).strip()
    return path.stem


def notebook_nav(folder: Path = NOTEBOOKS) -> list[dict[str, str]]:
    """`[{title: "notebooks/NAME.ipynb"}]` for every notebook in `folder`, sorted by file name."""
    return [{notebook_title(p): f"notebooks/{p.name}"} for p in sorted(folder.glob("*.ipynb"))]


def with_notebooks(nav: list[Any], folder: Path = NOTEBOOKS) -> list[Any]:
    """`nav` (mkdocs' `nav` list) with its "Notebooks" section set to `notebook_nav(folder)`."""
    return [{NOTEBOOKS_SECTION: notebook_nav(folder)} if isinstance(e, dict) and NOTEBOOKS_SECTION in e else e
            for e in nav]


def _table(columns: list[str], rows: list[list[str]]) -> list[str]:
    return [table_head(columns), *(table_row(str(c) for c in row) for row in rows)]


def render_record(data: dict[str, Any]) -> str:
    """A measured record (a `docs/results/*.json` with `title`, `command`, `date`, `machine`,
    `source`, `tables: [{caption, columns, rows}]`, `notes`, optionally `setup`) as Markdown."""
    lines = [f"## {data['title']}", "", f"Command: `{data['command']}`", "",
             f"Measured {data['date']} on {data['machine']}; {data['source']}.", ""]
    if data.get("setup"):
        lines += [data["setup"], ""]
    for table in data["tables"]:
        if table["caption"]:
            lines += [table["caption"] + ":", ""]
        lines += [*_table(table["columns"], table["rows"]), ""]
    for note in data["notes"]:
        lines += [note, ""]
    return "\n".join(lines)


def _machine(data: dict[str, Any]) -> str:
    v = data["versions"]
    return f"kbjax {v['kbjax']}, jax {v['jax']}, Python {v['python']}, {v['platform']}, {v['device']}"


def _int_keys(tree: Any) -> Any:
    """`tree` with its digit-string dict keys back to the ints JSON made strings of (prediction lengths)."""
    if isinstance(tree, dict):
        return {int(k) if k.isdigit() else k: _int_keys(v) for k, v in tree.items()}
    return tree


def render_reproduce(data: dict[str, Any]) -> str:
    """`kbjax reproduce`'s tables (`kbjax.studies.reproduce.summary_tables`) from its `reproduce.json`,
    headings one level down."""
    config = data["config"]
    track = config["tracking"]
    steps, total, dt = track["steps"], track["reference_steps"], config["dt"]
    scope = (f"all {steps} steps ({total * dt:.0f} s)" if steps == total else
             f"the first {steps} of its {total} steps ({steps * dt:.0f} of {total * dt:.0f} s; "
             "the controllers see the reference beyond)")
    tables = summary_tables(data["openloop"]["mean"], data["tracking"]["metrics"], config, scope,
                            _int_keys(data["openloop"]["by_length"]))
    tables = re.sub(r"^#", "##", tables, flags=re.MULTILINE)
    return tables + f"\nMachine: {_machine(data)}.\n"


def render_reproduce_time(data: dict[str, Any]) -> str:
    """The stage times (s) of a `reproduce.json` and the machine that ran it."""
    mode = data["config"]["mode"]
    rows = [[stage, f"{seconds:.1f}"] for stage, seconds in data["stage_s"].items()]
    return "\n".join([f"Stage times of the `kbjax reproduce` ({mode}) run whose tables are on the Results page:", "",
                      *_table(["stage", "s"], rows), "", f"Machine: {_machine(data)}.", ""])


def _from_json(render: Callable[[dict[str, Any]], str]) -> Callable[[Path | None], str]:
    return lambda path: render(json.loads(path.read_text()))


RENDERERS: dict[str, Callable[[Path | None], str]] = {
    "systems": lambda path: systems_list(),
    "reproduce": _from_json(render_reproduce),
    "reproduce-time": _from_json(render_reproduce_time),
    "record": _from_json(render_record),
}


def named_results(markdown: str) -> list[str]:
    """The `docs/results/` file names the markers of a page name."""
    return [m.group(2) for m in MARKER.finditer(markdown) if m.group(2)]


def render_page(markdown: str, results: Path = RESULTS) -> str:
    """`markdown` with every `<!-- kbjax:... -->` marker line replaced by what it stands for."""
    def replace(match: re.Match) -> str:
        kind, name = match.group(1), match.group(2)
        if kind not in RENDERERS:
            raise ValueError(f"unknown marker kbjax:{kind}; choose one of {sorted(RENDERERS)}")
        return RENDERERS[kind](None if name is None else results / name)

    return MARKER.sub(replace, markdown)


def on_config(config: Any) -> Any:
    """mkdocs hook: the Notebooks section of the navigation from the `notebooks/` folder."""
    config["nav"] = with_notebooks(config["nav"])
    return config


def on_page_markdown(markdown: str, page: Any, config: Any, files: Any) -> str:
    """mkdocs hook: the markers of a page filled in."""
    return render_page(markdown)
