"""The layered house (docs/architecture.md): the configuration is read at the edge, the layers
below take small typed values, and imports only point down."""
import ast
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "mcmc_coord"
#: the modules that may see a whole configuration
CONFIG_READERS = ("config.py", "workflows/", "api.py", "cli.py")


def _runconfig_users() -> list[str]:
    users = []
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = path.relative_to(PACKAGE).as_posix()
        for node in ast.walk(ast.parse(path.read_text())):
            names = [a.name for a in node.names] if isinstance(node, ast.ImportFrom) else []
            if "RunConfig" in names or (isinstance(node, ast.Attribute) and node.attr == "RunConfig"):
                users.append(rel)
                break
    return users


def test_only_the_edge_imports_the_configuration():
    """``RunConfig`` is imported by ``config``, ``workflows/``, ``api`` and ``cli`` only (planted:
    ``runner.execute`` taking a ``RunConfig`` again, with its import)."""
    outside = [m for m in _runconfig_users() if not m.startswith(CONFIG_READERS)]
    assert outside == []


def test_imports_point_down():
    """The import-linter layers contract (pyproject.toml) holds, function-level imports included
    (planted: ``store`` importing ``workflows`` inside a function)."""
    exe = shutil.which("lint-imports", path=str(Path(sys.executable).parent)) or shutil.which("lint-imports")
    assert exe, "import-linter is a dev dependency"
    out = subprocess.run([exe], cwd=ROOT, capture_output=True, text=True)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-2000:]
