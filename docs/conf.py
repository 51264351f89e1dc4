"""
Sphinx configuration of the sb3_road documentation site.

Build it from the repository root with ``python -m sphinx -W -b html docs docs/_build/html`` (``make docs``);
``tests/test_docs.py`` runs the same build with warnings as errors. The pages are the Markdown files of this folder
(read by myst-parser, so that they stay readable on GitHub as they are) and the API reference that autodoc makes
from the docstrings.
"""

import os
import re
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))  # the checkout's sb3_road, not another installed copy

import sb3_road  # noqa: E402

project = "sb3_road"
author = "sb3_road contributors"
copyright = "sb3_road contributors, MIT license"
version = release = sb3_road.__version__

extensions = ["myst_parser", "sphinx.ext.autodoc"]
source_suffix = {".md": "markdown"}
root_doc = "index"
exclude_patterns = ["_build", "Thumbs.db", ".DS_Store"]

# Markdown: `#heading` anchors for the headings of the pages (levels 1 to 3), so that links to them are checked
myst_heading_anchors = 3
myst_enable_extensions = ["dollarmath"]

# autodoc: members in source order, type hints in the signature, documented members only
autodoc_member_order = "bysource"
autodoc_typehints = "signature"
autodoc_default_options = {"members": True, "show-inheritance": True}

html_theme = "alabaster"
html_title = f"sb3_road {release}"
html_static_path: list[str] = []

# The guides: every Markdown page of docs/ that no toctree of index.md lists is added to its "Guides" toctree,
# so that a new page (docs/sweep.md, ...) is on the site as soon as it lands, and never an orphan.
FRONT_PAGES = ("index", "getting_started", "own_algorithm", "results", "api", "changelog")
GUIDES_MARKER = "<!-- more guides -->"


def _listed_pages(index_text: str) -> set[str]:
    listed, inside = set(), False
    for line in index_text.splitlines():
        stripped = line.strip()
        if stripped.startswith("```{toctree}"):
            inside = True
        elif inside and stripped.startswith("```"):
            inside = False
        elif inside and stripped and not stripped.startswith(":"):
            listed.add(stripped)
    return listed


# Files outside docs/ that a page of the site includes: a guide's link to one (which works on GitHub) points at
# the page that includes it, in the site's build only.
INCLUDED_ELSEWHERE = {
    "../benchmarks/README.md": "results.md#benchmarks",
    "../benchmarks/study/README.md": "results.md#the-study",
    "../benchmarks/study/JOURNAL.md": "results.md#the-study-s-journal",
    "../CHANGELOG.md": "changelog.md",
}
OUTSIDE_LINK = re.compile(r"\[([^\]]*)\]\((\.\./[^)\s#]+)\)")


def _outside_link(match: re.Match) -> str:
    text, target = match.group(1), match.group(2)
    if target in INCLUDED_ELSEWHERE:
        return f"[{text}]({INCLUDED_ELSEWHERE[target]})"
    path = os.path.normpath(os.path.join(HERE, target))
    if not target.endswith(".md") or not os.path.exists(path):
        # left to myst: another existing file (a config, a script) becomes a download link; a missing one fails
        return match.group(0)
    # a Markdown file of the repository that the site does not hold (Sphinx would look for it as a page): its path
    name = os.path.relpath(path, os.path.dirname(HERE))
    return text if text.strip("`") == name else f"{text} (`{name}`)"


def _rewrite_outside_links(app, docname: str, source: list[str]) -> None:
    source[0] = OUTSIDE_LINK.sub(_outside_link, source[0])


def _add_unlisted_guides(app, docname: str, source: list[str]) -> None:
    if docname != "index" or GUIDES_MARKER not in source[0]:
        return
    listed = _listed_pages(source[0])
    pages = sorted(name[:-3] for name in os.listdir(HERE) if name.endswith(".md"))
    extra = [page for page in pages if page not in listed and page not in FRONT_PAGES]
    source[0] = source[0].replace(GUIDES_MARKER, "\n".join(extra))


def setup(app):
    app.connect("source-read", _add_unlisted_guides)
    app.connect("source-read", _rewrite_outside_links)
