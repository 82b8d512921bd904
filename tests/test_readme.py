"""The README is a front door: short, the two set-up commands near the top (CI runs the test
command), its figure small and in the repository, and its results table the numbers of the
`kbjax reproduce` run on the docs' Results page (`docs/results/reproduce.json`)."""

import json
import re
from pathlib import Path

ROOT = Path(__file__).parent.parent
README = ROOT / "README.md"
MAIN_JOB = "pip install -e . && kbjax reproduce --quick"
TESTS = 'pip install -e ".[test]" && python -m pytest'


def test_readme_is_short_with_both_commands_in_its_first_40_lines():
    lines = README.read_text().splitlines()
    assert len(lines) <= 150, f"README.md has {len(lines)} lines"
    top = [line.strip() for line in lines[:40]]
    assert MAIN_JOB in top and TESTS in top


def test_ci_runs_the_readmes_test_command():
    ci = (ROOT / ".ci" / "run").read_text()
    assert 'pip install -e ".[test]"' in ci and "python3 -m pytest\n" in ci


def test_readme_figure_is_in_the_repository_and_small():
    figures = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", README.read_text())
    assert len(figures) == 1
    path = ROOT / figures[0]
    assert path.is_file() and path.suffix == ".png" and path.stat().st_size < 200_000


def test_readme_table_is_the_results_pages_reproduce_run():
    data = json.loads((ROOT / "docs" / "results" / "reproduce.json").read_text())
    ours, paper = data["tracking"]["metrics"], data["tracking"]["paper_table_III"]
    text = README.read_text().split("## The paper's results beside ours")[1].split("\n## ")[0]
    rows = [line for line in text.splitlines() if line.startswith("| ") and not line.startswith("| controller")]
    assert len(rows) == len(ours)
    for row in rows:
        name, *cells = [c.strip() for c in row.strip("|").split("|")]
        for key, value in zip(("e_x0y0", "e_x1y1", "e_th0", "e_th1"), cells, strict=True):
            expected = f"{ours[name][key]:.4f}" + (f" ({paper[name][key]:.4f})" if name in paper else "")
            assert value == expected, (name, key)


def test_readme_links_point_to_files():
    for target in re.findall(r"\]\(([^)#]+)\)", README.read_text()):
        if not target.startswith("http"):
            assert (ROOT / target).exists(), target
