"""The README is real: its quick-start commands run (the first here, the second by CI), and so
does every Python block, alone and in order."""

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def quickstart_commands():
    text = (ROOT / "README.md").read_text()
    block = re.search(r"## Quick start.*?```bash\n(.*?)```", text, re.S).group(1)
    return [re.sub(r"\s+#.*$", "", line).strip() for line in block.strip().splitlines()]


def test_quickstart_has_exactly_two_commands():
    cmds = quickstart_commands()
    assert len(cmds) == 2
    assert cmds[0].startswith("pip install") and "mpc-casadi reproduce" in cmds[0]
    assert cmds[1].startswith("pip install") and cmds[1].endswith("pytest")


def test_ci_runs_the_readme_test_command():
    ci = (ROOT / ".ci" / "run").read_text()
    pattern = re.search(r"grep -m1 -E '(.*?)' README.md", ci).group(1)
    matches = [c for c in quickstart_commands() if re.match(pattern, c)]
    assert matches == [quickstart_commands()[1]]


def test_first_quickstart_command_runs_on_defaults(tmp_path):
    """Install into a fresh virtual environment from a copy of the tree and run the main job."""
    src = tmp_path / "src"
    shutil.copytree(
        ROOT,
        src,
        ignore=shutil.ignore_patterns(
            ".git",
            ".venv",
            "results",
            "__pycache__",
            "*.egg-info",
            "build",
            ".pytest_cache",
            ".hypothesis",
        ),
    )
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--system-site-packages", str(venv)], check=True)
    env = dict(
        os.environ, PATH=f"{venv / 'bin'}{os.pathsep}{os.environ['PATH']}", VIRTUAL_ENV=str(venv)
    )
    env.pop("PYTHONPATH", None)
    proc = subprocess.run(
        ["bash", "-c", quickstart_commands()[0]],
        cwd=src,
        env=env,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    out = src / "results" / "paper_reproduction"
    for name in (
        "results.csv",
        "results.json",
        "fig2_step_response.png",
        "fig3_overshoot.png",
        "fig4_settling.png",
        "fig5_final_pitch.png",
    ):
        assert (out / name).stat().st_size > 0, name
    import json

    rows = json.loads((out / "results.json").read_text())["rows"]
    assert {r["Np"] for r in rows} == {25, 50, 75, 100}
    assert any(r["preset"] == "onboard" for r in rows)


def test_readme_api_example_runs():
    text = (ROOT / "README.md").read_text()
    code = re.search(r"## API in a few lines\n\n```python\n(.*?)```", text, re.S).group(1)
    namespace: dict = {}
    exec(compile(code, "README.md", "exec"), namespace)
    u = namespace["u"]
    assert u.shape == (2,)
    assert all(0.7 <= v <= 10.0 for v in u)
    assert namespace["ctrl"].log[-1].source == "qp"


def test_every_readme_python_block_runs_in_order():
    """The README's later examples (nonlinear MPC) build on the first one and run as written."""
    text = (ROOT / "README.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, re.S)
    assert len(blocks) >= 2
    namespace: dict = {}
    for code in blocks:
        exec(compile(code, "README.md", "exec"), namespace)
    res = namespace["res"]
    assert res.limit_violations() == 0
    assert abs(res.y_true[-1, 0] - 1.0) < 0.05  # the NMPC example reaches the 1 m set-point


def readme_python_blocks() -> list[str]:
    return re.findall(r"```python\n(.*?)```", (ROOT / "README.md").read_text(), re.S)


@pytest.mark.parametrize("index", range(len(readme_python_blocks())))
def test_each_readme_python_block_runs_alone(index):
    """Every block has its own imports: it runs in a fresh namespace, without the ones before."""
    code = readme_python_blocks()[index]
    namespace: dict = {}
    exec(compile(code, f"README.md block {index}", "exec"), namespace)
    if "res" in namespace:  # the NMPC example
        res = namespace["res"]
        assert res.limit_violations() == 0
        assert abs(res.y_true[-1, 0] - 1.0) < 0.05
    if "ctrl" in namespace:  # the linear API example
        assert namespace["ctrl"].log[-1].source == "qp"


def test_readme_lists_every_example():
    text = (ROOT / "README.md").read_text()
    section = re.search(r"## Examples\n(.*?)\n## ", text, re.S).group(1)
    for path in sorted((ROOT / "examples").glob("*.py")):
        assert f"`examples/{path.name}`" in section, path.name
