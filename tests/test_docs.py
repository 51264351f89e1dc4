"""
The documentation: the Sphinx site builds with warnings as errors (broken internal links included), every public
name documents its parameters, and the code blocks of the guides marked ``<!-- runnable -->`` run.
"""

import inspect
import os
import re
import shutil
import subprocess
import sys

import pytest

import sb3_road

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DOCS = os.path.join(ROOT, "docs")
RUNNABLE = re.compile(r"<!-- runnable -->\s*\n```python\n(.*?)\n```", re.DOTALL)


def sphinx_build(source: str, out: str) -> subprocess.CompletedProcess:
    """Build the HTML site from ``source`` with every warning an error (-W), all of them reported (--keep-going)."""
    pytest.importorskip("sphinx", reason="Sphinx is not installed: pip install 'sb3_road[docs]'")
    pytest.importorskip("myst_parser", reason="myst-parser is not installed: pip install 'sb3_road[docs]'")
    command = [sys.executable, "-m", "sphinx", "-W", "--keep-going", "-E", "-q", "-b", "html", source, out]
    env = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""), OMP_NUM_THREADS="1")
    return subprocess.run(command, capture_output=True, text=True, timeout=600, env=env)


def test_docs_build_without_warnings(tmp_path):
    result = sphinx_build(DOCS, str(tmp_path / "html"))
    assert result.returncode == 0, result.stderr[-5000:]
    pages = {name for name in os.listdir(tmp_path / "html") if name.endswith(".html")}
    guides = {name[:-3] + ".html" for name in os.listdir(DOCS) if name.endswith(".md")}
    assert guides <= pages  # every Markdown page of docs/ is a page of the site
    api = (tmp_path / "html" / "api.html").read_text()
    for name in ("sb3_road.CQL", "sb3_road.CQL.pretrain", "sb3_road.MixedReplayBuffer", "sb3_road.mixing.UCB"):
        assert f'id="{name}"' in api  # autodoc found it


def test_broken_internal_links_fail_the_build(tmp_path):
    source = tmp_path / "docs"
    source.mkdir()
    shutil.copy(os.path.join(DOCS, "conf.py"), source)
    (source / "index.md").write_text(
        "# Index\n\n```{toctree}\nother\n```\n\nSee [the other page](other.md#a-section) and [a page](missing.md).\n"
    )
    (tmp_path / "settings.yml").write_text("a: 1\n")  # files of the repository outside docs/
    (tmp_path / "NOTES.md").write_text("# Notes\n")
    (source / "other.md").write_text(
        "# Other\n\n## A section\n\nBack to [a heading that is not there](index.md#nowhere). "
        "The [settings](../settings.yml) and [notes](../NOTES.md) exist, [the old settings](../old-settings.yml) do not.\n"
    )
    result = sphinx_build(str(source), str(tmp_path / "html"))
    assert result.returncode != 0
    assert "missing" in result.stderr and "nowhere" in result.stderr and "old-settings.yml" in result.stderr
    for good in ("a-section", "'../settings.yml'", "NOTES"):
        assert good not in result.stderr  # the good links resolved


def test_a_new_guide_joins_the_site(tmp_path):
    # a page that lands in docs/ without an entry in index.md is added to the Guides toctree, not left an orphan
    source = tmp_path / "docs"
    source.mkdir()
    shutil.copy(os.path.join(DOCS, "conf.py"), source)
    (source / "index.md").write_text("# Index\n\n```{toctree}\n:caption: Guides\n\nlisted\n<!-- more guides -->\n```\n")
    (source / "listed.md").write_text("# Listed\n")
    (source / "sweep.md").write_text("# Sweeps\n\nSee [the listed page](listed.md).\n")
    result = sphinx_build(str(source), str(tmp_path / "html"))
    assert result.returncode == 0, result.stderr[-3000:]
    index = (tmp_path / "html" / "index.html").read_text()
    assert 'href="listed.html"' in index and 'href="sweep.html"' in index


def _public_objects():
    for name in sb3_road.__all__:
        value = getattr(sb3_road, name)
        if inspect.ismodule(value):
            yield name, value
            yield from ((f"{name}.{sub}", getattr(value, sub)) for sub in value.__all__)
        elif not name.startswith("__"):
            yield name, value


def _documented_parameters(obj) -> tuple[str, list[str]]:
    """
    :return: the docstring that documents ``obj``'s arguments, and the names of those arguments. A class documents
        its constructor's arguments in its own docstring (SB3's style) or in ``__init__``'s; a class that inherits
        its constructor (Cal-QL: "the same parameters as CQL") is held to the docstring of the class that defines it.
    """
    if inspect.isclass(obj):
        if issubclass(obj, tuple) and hasattr(obj, "_fields"):  # a NamedTuple: its fields are documented as members
            return inspect.getdoc(obj) or "", []
        owner = next(klass for klass in obj.__mro__ if "__init__" in klass.__dict__)
        doc = (inspect.getdoc(owner) or "") + "\n" + (owner.__dict__["__init__"].__doc__ or "")
        function = owner.__dict__["__init__"]
    else:
        doc, function = inspect.getdoc(obj) or "", obj
    parameters = inspect.signature(function).parameters.values()
    names = [p.name for p in parameters if p.kind != p.VAR_POSITIONAL]
    return doc, [name for name in names if name not in ("self", "cls") and not name.startswith("_")]


@pytest.mark.parametrize("name, obj", list(_public_objects()), ids=[name for name, _ in _public_objects()])
def test_public_names_document_their_parameters(name, obj):
    if not (inspect.isclass(obj) or inspect.isfunction(obj) or inspect.ismodule(obj)):
        return  # data (a registry dict, a tuple): nothing to call
    doc = inspect.getdoc(obj)
    assert doc and doc.strip(), f"{name} has no docstring"
    if inspect.ismodule(obj):
        return
    doc, parameters = _documented_parameters(obj)
    missing = [p for p in parameters if f":param {p}:" not in doc]
    assert not missing, f"{name} does not document its parameters {missing} (as ':param NAME: ...')"


def _runnable_pages():
    pages = sorted(name for name in os.listdir(DOCS) if name.endswith(".md"))
    return [name for name in pages if RUNNABLE.search(open(os.path.join(DOCS, name)).read())]


def test_some_guides_have_runnable_blocks():
    assert {"getting_started.md", "own_algorithm.md"} <= set(_runnable_pages())


@pytest.mark.parametrize("page", _runnable_pages())
def test_runnable_blocks_run(page, tmp_path):
    """The blocks of a page run in order, as one script (a later block may use what an earlier one made)."""
    blocks = RUNNABLE.findall(open(os.path.join(DOCS, page)).read())
    script = tmp_path / "blocks.py"
    script.write_text("import torch\ntorch.set_num_threads(1)\n" + "\n\n".join(blocks) + "\n")
    env = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""), OMP_NUM_THREADS="1")
    env["MINARI_DATASETS_PATH"] = str(tmp_path / "minari")
    result = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=300, cwd=tmp_path, env=env)
    assert result.returncode == 0, f"a runnable block of docs/{page} failed:\n{result.stderr[-3000:]}"
