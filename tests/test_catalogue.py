"""docs/hardening.md's catalogue of bad inputs and faults: every row names a test, and every named test exists."""

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
CATALOGUE = ROOT / "docs" / "hardening.md"
TEST_REF = re.compile(r"`(tests/(?:\w+/)?test_\w+\.py)::(\w+)`")


def catalogue_rows() -> list[list[str]]:
    """The cells of every body row of the markdown tables in the catalogue (header and rule rows dropped)."""
    rows = []
    for line in CATALOGUE.read_text().splitlines():
        if not line.startswith("|") or set(line) <= set("|-: "):
            continue
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if cells[-1].lower() != "test":  # the header row
            rows.append(cells)
    return rows


def defined_tests(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) and node.name.startswith("test"):
            names.add(node.name)
    return names


def test_the_catalogue_has_rows():
    assert len(catalogue_rows()) >= 30


def test_every_row_names_a_test_that_exists():
    missing, untested = [], []
    cache: dict[str, set[str]] = {}
    for cells in catalogue_rows():
        refs = TEST_REF.findall(cells[-1])
        if not refs:
            untested.append(cells[0])
        for file, name in refs:
            if file not in cache:
                path = ROOT / file
                cache[file] = defined_tests(path) if path.exists() else set()
            if name not in cache[file]:
                missing.append(f"{file}::{name} (row: {cells[0]})")
    assert not untested, f"catalogue rows without a test: {untested}"
    assert not missing, f"catalogue rows naming tests that do not exist: {missing}"
