import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_ruff_clean():
    ruff = shutil.which("ruff") or str(Path(sys.executable).with_name("ruff"))
    r = subprocess.run([ruff, "check", "operator", "channel", "slave", "shared", "tests", "deploy"],
                       cwd=ROOT, capture_output=True, text=True, check=False)
    assert r.returncode == 0, r.stdout + r.stderr


def test_operator_folder_does_not_shadow_the_standard_library():
    r = subprocess.run([sys.executable, "-c", "import operator; print(operator.__file__)"], cwd=ROOT,
                       capture_output=True, text=True, check=True)
    assert not r.stdout.strip().startswith(str(ROOT)), r.stdout
