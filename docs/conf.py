"""Sphinx configuration of the mpc_casadi documentation (MyST Markdown, executed notebooks)."""

from __future__ import annotations

import importlib
import inspect
import pkgutil
import re
from pathlib import Path

import mpc_casadi

project = "mpc_casadi"
author = "mpc_casadi contributors"
copyright = "mpc_casadi contributors"
release = mpc_casadi.__version__
version = release

extensions = [
    "myst_nb",  # MyST Markdown + executed text notebooks ({code-cell})
    "sphinx.ext.autodoc",
    "sphinx.ext.autosummary",
    "sphinx.ext.napoleon",  # numpydoc-style sections, lenient about formatting
    "sphinx.ext.mathjax",
    "sphinx.ext.viewcode",
]

source_suffix = {".rst": "restructuredtext", ".md": "myst-nb"}  # .rst first: autosummary stubs
exclude_patterns = ["_build", "jupyter_execute", "**.ipynb_checkpoints"]
templates_path = ["_templates"]

# -- executed examples ------------------------------------------------------------------------
# Every {code-cell} is run on every build; an exception in a cell fails the build.
nb_execution_mode = "force"
nb_execution_raise_on_error = True
nb_execution_show_tb = True
nb_execution_timeout = 300
nb_merge_streams = True
myst_enable_extensions = ["colon_fence", "dollarmath", "deflist"]
myst_heading_anchors = 3

# -- API reference ----------------------------------------------------------------------------
# docs/api/index.rst lists the packages; _templates/autosummary/module.rst documents each package's
# __all__ on its page and gives every public module of it a page (see autosummary_context below).
autosummary_generate = True
autodoc_typehints = "description"  # type hints go into the parameter list, not the signature
autodoc_member_order = "bysource"
autodoc_default_options = {"show-inheritance": True}
napoleon_google_docstring = False
napoleon_numpy_docstring = True
napoleon_use_rtype = False
napoleon_attr_annotations = True
nitpicky = False  # unresolved cross-references (numpy, casadi types) are not errors

# -- HTML -------------------------------------------------------------------------------------
html_theme = "furo"
html_title = f"mpc_casadi {release}"


def _api_packages() -> list[str]:
    """The packages listed in docs/api/index.rst (the one place where packages are named)."""
    text = (Path(__file__).parent / "api" / "index.rst").read_text()
    return re.findall(r"^ {3}(mpc_casadi[\w.]*)\s*$", text, re.M)


def _reexported(packages: list[str]) -> dict[str, list[str]]:
    """Names each page must leave out, so that every class and function is documented once.

    An object is documented on the page of the first package (in docs/api/index.rst order) that
    exports it in ``__all__`` — that is the name users import — and otherwise on its module's
    page. Returns, for each module and each later package that also exports it, the names to
    leave out: an object documented twice would make every cross-reference to it ambiguous.
    """
    exports = []
    for pkg in packages:
        mod = importlib.import_module(pkg)
        for name in getattr(mod, "__all__", ()):
            obj = getattr(mod, name)
            if inspect.isclass(obj) or inspect.isfunction(obj):
                exports.append((pkg, name, obj))
    # objects defined in a listed package's own __init__ belong to that package's page
    claimed = {(o.__module__, o.__qualname__) for pkg, _, o in exports if o.__module__ == pkg}
    out: dict[str, list[str]] = {}
    for pkg, name, obj in exports:
        key = (obj.__module__, obj.__qualname__)
        if obj.__module__ == pkg:
            continue
        if key in claimed:
            out.setdefault(pkg, []).append(name)
        else:
            claimed.add(key)
            out.setdefault(obj.__module__, []).append(name)
    return out


# Read by _templates/autosummary/module.rst: a package page lists its plain modules (sub-packages
# are entries of docs/api/index.rst: adding one to the reference is one line there), and a module
# page leaves out what its package already documents.
_packages = _api_packages()
autosummary_context = {
    "subpackages": sorted(
        set(_packages)
        | {
            name
            for _, name, is_pkg in pkgutil.walk_packages(mpc_casadi.__path__, "mpc_casadi.")
            if is_pkg
        }
    ),
    "reexported": _reexported(_packages),
}


# -- docstrings: ``|x|`` is an absolute value, not a reST substitution ------------------------
_LITERAL = re.compile(r"(``.+?``|`[^`]+`)")
_TABLE_ROW = re.compile(r"^\s*[|+].*[|+]\s*$")


def _escape_bars(app, what, name, obj, options, lines: list[str]) -> None:
    """Escape ``|`` outside literals and roles, so ``|u − u_ref|`` renders as written.

    The docstrings write absolute values and norms with bars (``|f − f_ref|``); reST would read
    them as undefined substitutions, an error under ``-W``. Left alone: everything between
    backticks (literals, ``:math:`` roles), lines that look like table rows, and the indented
    body of a block that a line ending in ``::`` opens (``.. math::``, literal blocks).
    """
    block_indent: int | None = None
    for i, line in enumerate(lines):
        indent = len(line) - len(line.lstrip())
        if block_indent is not None and (not line.strip() or indent > block_indent):
            continue
        block_indent = indent if line.rstrip().endswith("::") else None
        if "|" not in line or _TABLE_ROW.match(line):
            continue
        parts = _LITERAL.split(line)
        lines[i] = "".join(
            p if k % 2 else re.sub(r"(?<!\\)\|", r"\\|", p) for k, p in enumerate(parts)
        )


def setup(app):
    """Register the docstring hook."""
    app.connect("autodoc-process-docstring", _escape_bars)
