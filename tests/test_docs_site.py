"""The documentation site's nav (mkdocs.yml) names every page under docs/, and only pages that exist.

``mkdocs build --strict`` (CI, the ``docs`` extra) refuses a page left out of the nav too, but only where mkdocs is
installed; this reads mkdocs.yml with PyYAML alone, so a new report under docs/ that nobody added to the nav fails
the ordinary test run. A page kept out of the nav on purpose goes in ``not_in_nav`` (one gitignore-style pattern a
line, with a comment saying why).
"""

from fnmatch import fnmatch
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parent.parent
CONFIG = ROOT / "mkdocs.yml"


def _config() -> dict:
    return yaml.safe_load(CONFIG.read_text(encoding="utf-8"))


def _nav_pages(entry) -> list[str]:
    """Every local page a nav entry names (a string, a ``{title: page}`` mapping, a list, or nested sections)."""
    if isinstance(entry, str):
        return [] if "://" in entry else [entry]
    if isinstance(entry, list):
        return [page for item in entry for page in _nav_pages(item)]
    if isinstance(entry, dict):
        return [page for value in entry.values() for page in _nav_pages(value)]
    raise TypeError(f"a nav entry must be a page, a mapping or a list, got {entry!r}")


def _not_in_nav(config: dict) -> list[str]:
    text = config.get("not_in_nav") or ""
    return [line.strip().lstrip("/") for line in text.splitlines() if line.strip() and not line.startswith("#")]


def test_nav_pages_parse():
    assert _nav_pages(["a.md", {"A": "b.md"}, {"S": [{"C": "d/c.md"}, "e.md", "https://x.org"]}]) == [
        "a.md",
        "b.md",
        "d/c.md",
        "e.md",
    ]
    with pytest.raises(TypeError, match="nav entry"):
        _nav_pages([3])


def test_every_docs_page_is_in_the_nav():
    config = _config()
    docs = ROOT / config.get("docs_dir", "docs")
    pages = {p.relative_to(docs).as_posix() for p in docs.rglob("*.md")}
    nav = _nav_pages(config["nav"])
    patterns = _not_in_nav(config)
    left_out = sorted(p for p in pages - set(nav) if not any(fnmatch(p, pat) for pat in patterns))
    assert not left_out, f"pages under docs/ in neither the nav nor not_in_nav of mkdocs.yml: {left_out}"
    missing = sorted(set(nav) - pages)
    assert not missing, f"mkdocs.yml's nav names pages that do not exist under docs/: {missing}"
    repeated = sorted({p for p in nav if nav.count(p) > 1})
    assert not repeated, f"pages in the nav twice: {repeated}"
