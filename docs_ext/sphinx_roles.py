"""A griffe extension for the documentation site: the docstrings' Sphinx roles as links.

The docstrings name other objects with Sphinx roles (``:class:`Formation```, ``:func:`~formation_env.simulate```),
which Markdown would print as they are. Before mkdocstrings renders a docstring this rewrites each role to an
*optional* cross-reference of mkdocs-autorefs: a link where the object is on an API page, plain code where it is
not (an object left out of the reference is not an error of the strict build). A name is resolved in the scope of
the object whose docstring holds it (its module's imports included), as Sphinx would; ``~`` shows the last
component only.
"""

from __future__ import annotations

import re
from typing import Any

import griffe

__all__ = ["SphinxRoles", "rewrite_roles"]

ROLE = re.compile(r":(?:py:)?(?:class|func|mod|meth|attr|data|exc|obj|const|type):`(~?)([^`<>]+?)`")


def _resolve(obj: griffe.Object, name: str) -> str:
    """The full path of ``name`` as seen from ``obj``, or ``name`` itself when griffe cannot resolve it."""
    head, _, rest = name.partition(".")
    scope: griffe.Object | None = obj
    while scope is not None:
        try:
            resolved = scope.resolve(head)
        except (griffe.NameResolutionError, AttributeError, KeyError):
            scope = scope.parent
            continue
        return f"{resolved}.{rest}" if rest else resolved
    return name


def rewrite_roles(text: str, obj: griffe.Object) -> str:
    """``text`` with every Sphinx role replaced by an optional autorefs link (HTML the Markdown passes through)."""

    def link(match: re.Match[str]) -> str:
        tilde, name = match.group(1), match.group(2).strip()
        name = name.lstrip(".")
        shown = name.rsplit(".", 1)[-1] if tilde else name
        return f'<autoref identifier="{_resolve(obj, name)}" optional><code>{shown}</code></autoref>'

    return ROLE.sub(link, text)


class SphinxRoles(griffe.Extension):
    """Rewrites the Sphinx roles of every docstring of a loaded package (see the module docstring)."""

    def on_package(self, *, pkg: griffe.Module, **kwargs: Any) -> None:
        stack: list[griffe.Object] = [pkg]
        while stack:
            obj = stack.pop()
            if obj.docstring is not None:
                obj.docstring.value = rewrite_roles(obj.docstring.value, obj)
            stack.extend(member for member in obj.members.values() if not member.is_alias)
