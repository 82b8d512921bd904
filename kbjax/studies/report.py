"""Markdown reports of the studies: table rows, the cell "ours (paper)", and the versions footer.

Every report a study writes ends with `kbjax.provenance.versions_markdown()` (its Markdown) or
carries `versions()` under `"versions"` (its JSON), so a result names the code that made it.
"""

from collections.abc import Iterable, Sequence
from pathlib import Path

from kbjax.evaluation import ERRORS
from kbjax.io import write_json, write_text
from kbjax.provenance import versions, versions_markdown

__all__ = ["cell", "error_columns", "table_head", "table_row", "with_versions", "write_json_report",
           "write_markdown"]


def table_row(cells: Iterable[str]) -> str:
    """One Markdown table row `| a | b |` of the strings `cells` (no newline)."""
    return "| " + " | ".join(cells) + " |"


def table_head(columns: Sequence[str]) -> str:
    """The header row of `columns` and the separator line below it (no final newline)."""
    return table_row(columns) + "\n" + "|---" * len(columns) + "|"


def cell(ours: float, paper: float | None, digits: int) -> str:
    """`ours (paper)` with `digits` decimals; `ours (-)` where the paper has no value."""
    return f"{ours:.{digits}f}" + (f" ({paper:.{digits}f})" if paper is not None else " (-)")


def error_columns(units: bool = True) -> list[str]:
    """The open-loop errors' column names (`kbjax.evaluation.ERRORS`), with `(1e-4 unit)` if `units`."""
    return [f"{key} (1e-4 {unit})" if units else key for key, _, _, unit in ERRORS]


def with_versions(text: str) -> str:
    """`text`, a blank line and the versions footer."""
    return text + "\n" + versions_markdown()


def write_markdown(path: str | Path, text: str) -> str:
    """Write `with_versions(text)` to `path` atomically; returns what was written."""
    text = with_versions(text)
    write_text(path, text)
    return text


def write_json_report(path: str | Path, payload: dict, indent: int = 1) -> None:
    """Write `payload` with `"versions"` added last to `path` atomically (`kbjax.io.write_json`)."""
    write_json(path, {**payload, "versions": versions()}, indent)
