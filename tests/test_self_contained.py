import re
from pathlib import Path

from mpc_casadi.qp import testsets
from mpc_casadi.qp.testsets import DENSE_DIR, MAROS_MESZAROS_DIR

ROOT = Path(__file__).resolve().parents[1]
OUTSIDE = re.compile(r"\.\./shared|shared/qp_testsets|parents\[\d+\]\s*/\s*['\"]shared")


def test_packaged_test_sets_carry_their_licence():
    for folder in (DENSE_DIR, MAROS_MESZAROS_DIR):
        assert (folder / "LICENSE").is_file() and (folder / "README.md").is_file()
    assert (DENSE_DIR / "NOTICE").is_file()
    assert testsets.testset_dir() == DENSE_DIR and len(testsets.testset_names()) == 60
    assert len(list(MAROS_MESZAROS_DIR.glob("*.mat"))) == 45


def test_no_code_reads_outside_the_repository():
    offenders = []
    for sub in ("mpc_casadi", "models", "solvers", "tests", "experiments", "examples", ".ci"):
        for path in (ROOT / sub).rglob("*"):
            if path.suffix in (".py", ".sh", "") and path.is_file() and path != Path(__file__):
                text = path.read_text(errors="ignore")
                if OUTSIDE.search(text):
                    offenders.append(str(path.relative_to(ROOT)))
    assert offenders == []
