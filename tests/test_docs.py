"""Cheap invariants of the documentation site (the build itself runs in CI, not here)."""

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
DOCS_CMD = 'pip install -e ".[docs]" && sphinx-build -W --keep-going -b html docs docs/_build/html'


def toctree_entries(page: Path) -> list[str]:
    """Entries of every ``{toctree}`` block of a MyST page (options and blank lines dropped)."""
    blocks = re.findall(r"```\{toctree\}\n(.*?)```", page.read_text(), re.S)
    return [
        line.strip()
        for block in blocks
        for line in block.splitlines()
        if line.strip() and not line.strip().startswith(":")
    ]


def tutorial_pages() -> list[Path]:
    return sorted(p for p in (DOCS / "tutorials").glob("*.md") if p.name != "index.md")


def experiment_folders() -> list[Path]:
    return sorted(p for p in (ROOT / "experiments").iterdir() if (p / "run.py").is_file())


def test_top_level_toctree_pages_exist():
    entries = toctree_entries(DOCS / "index.md")
    assert entries == [
        "getting_started", "tutorials/index", "examples", "experiments/index", "api/index"
    ]
    for entry in entries:
        assert (DOCS / f"{entry}.md").is_file() or (DOCS / f"{entry}.rst").is_file(), entry


def test_every_tutorial_page_is_in_the_toctree():
    listed = toctree_entries(DOCS / "tutorials" / "index.md")
    on_disk = [p.stem for p in tutorial_pages()]
    assert sorted(listed) == sorted(on_disk)
    assert len(listed) == len(set(listed))
    for name in ("linear_model", "casadi_model", "comparing_backends", "codegen",
                 "delphin2_reproduction"):
        assert name in listed


@pytest.mark.parametrize("page", [DOCS / "getting_started.md", *tutorial_pages()],
                         ids=lambda p: p.stem)
def test_examples_are_executed_code_cells(page):
    text = page.read_text()
    assert text.startswith("---\nfile_format: mystnb\nkernelspec:\n  name: python3\n"), page.name
    assert text.count("```{code-cell} ipython3") >= 2, page.name
    # Python examples are code cells (executed), never literal blocks
    assert "```python" not in text, page.name


def test_every_experiment_folder_has_a_page_that_includes_its_readme():
    folders = experiment_folders()
    assert folders
    pages = {p.stem for p in (DOCS / "experiments").glob("*.md") if p.name != "index.md"}
    missing = sorted({f.name for f in folders} - pages)
    assert not missing, f"add docs/experiments/<name>.md (it includes the README) for {missing}"
    assert pages == {f.name for f in folders}, "a docs/experiments page without its folder"
    for folder in folders:
        text = (DOCS / "experiments" / f"{folder.name}.md").read_text()
        assert f"```{{include}} ../../experiments/{folder.name}/README.md\n```" in text
        assert (folder / "README.md").is_file()
    # the index picks every experiment page up
    assert toctree_entries(DOCS / "experiments" / "index.md") == ["*"]
    assert ":glob:" in (DOCS / "experiments" / "index.md").read_text()


def test_every_package_is_in_the_api_reference():
    listed = re.findall(r"^ {3}(mpc_casadi[\w.]*)\s*$", (DOCS / "api" / "index.rst").read_text(),
                        re.M)
    # every layer package (a folder of mpc_casadi/ with an __init__.py; data folders such as
    # codegen/templates are not, nor the deprecated aliases models/ and solvers/); the recursive
    # autosummary documents their sub-packages (mpc_casadi.qp.solvers) on the layer's page
    pkg = ROOT / "mpc_casadi"
    layers = sorted(
        f"mpc_casadi.{d.name}" for d in pkg.iterdir()
        if (d / "__init__.py").is_file() and d.name not in ("models", "solvers")
    )
    assert "mpc_casadi.codegen" in layers
    missing = sorted(set(layers) - set(listed))
    assert not missing, f"add one line per package to docs/api/index.rst: {missing}"
    assert sorted(listed) == sorted(["mpc_casadi", *layers])


def test_docs_extra_and_execution_settings():
    tomllib = pytest.importorskip("tomllib")
    extra = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"][
        "optional-dependencies"
    ]["docs"]
    names = {re.split(r"[<>=\[ ]", req)[0] for req in extra}
    assert {"sphinx", "myst-nb", "furo", "ipykernel"} <= names
    conf = (DOCS / "conf.py").read_text()
    assert 'nb_execution_mode = "force"' in conf
    assert "nb_execution_raise_on_error = True" in conf


def test_readme_mentions_the_docs_build_command():
    readme = (ROOT / "README.md").read_text()
    block = re.search(r"## Documentation\n.*?```bash\n(.*?)```", readme, re.S).group(1)
    assert block.strip() == DOCS_CMD


def test_ci_runs_the_readme_docs_command():
    ci = (ROOT / ".ci" / "run").read_text()
    patterns = re.findall(r"grep -m1 -E '(.*?)' README.md", ci)
    docs_patterns = [p for p in patterns if "docs" in p]
    assert len(docs_patterns) == 1
    readme_lines = (ROOT / "README.md").read_text().splitlines()
    matches = [line for line in readme_lines if re.match(docs_patterns[0], line)]
    assert matches[:1] == [DOCS_CMD]
    # built only after the tests passed, before the final exit
    assert ci.index("README test command") < ci.index("docs_cmd") < ci.rindex('exit "$rc"')
