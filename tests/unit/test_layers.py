"""The library ``mtd`` imports none of its users (services, deploy, bench, cli)."""

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
USERS = ("services", "deploy", "bench", "cli")

# Import every module of mtd in a fresh interpreter, then list which of the user packages got loaded.
# A package's __main__ is a script that runs when imported (the AST check below covers it).
_PROBE = f"""
import importlib, pkgutil, sys
import mtd
names = [m.name for m in pkgutil.walk_packages(mtd.__path__, "mtd.") if not m.name.endswith(".__main__")]
for name in names:
    importlib.import_module(name)
loaded = sorted(k for k in sys.modules if k.split(".")[0] in {USERS!r})
print(len(names))
print(",".join(loaded))
"""


def test_importing_every_mtd_module_loads_no_user_package():
    """Every module under mtd/ imports, and none of services, deploy, bench or cli comes with it."""
    proc = subprocess.run([sys.executable, "-c", _PROBE], cwd=ROOT, capture_output=True, text=True,
                          timeout=120, check=False)
    assert proc.returncode == 0, proc.stderr
    count, loaded = proc.stdout.splitlines()
    assert int(count) >= 40, f"walked only {count} modules of mtd"
    assert loaded == "", f"importing mtd loaded {loaded}"


def _imported_roots(path: Path) -> set[str]:
    roots = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            roots.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            roots.add(node.module.split(".")[0])
    return roots


def test_no_mtd_source_imports_a_user_package_even_lazily():
    """No import statement in mtd/, at module level or inside a function, names a user package."""
    offenders = {str(p.relative_to(ROOT)): sorted(_imported_roots(p) & set(USERS))
                 for p in sorted((ROOT / "mtd").rglob("*.py"))}
    assert {k: v for k, v in offenders.items() if v} == {}


def test_the_probe_sees_a_user_import(tmp_path):
    """The AST check finds an import of deploy inside a function (so the check above can fail)."""
    src = tmp_path / "m.py"
    src.write_text("def f():\n    from deploy.launcher import main\n    return main\n")
    assert _imported_roots(src) & set(USERS) == {"deploy"}
