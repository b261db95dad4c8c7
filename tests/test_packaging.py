"""The distribution's import names: one `armbridge` namespace over the owner's folders (docs/interfaces.md
"Packaging"). Nothing imports the folder names `bridge`, `drivers` or `firmware_sim` as top-level packages,
which would collide with other distributions' packages of those names in a shared environment."""

import ast
import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = {"bridge": "armbridge", "drivers": "armbridge.drivers", "firmware_sim": "armbridge.firmware_sim"}


def _packages_on_disk() -> set[str]:
    out = set()
    for folder, name in FOLDERS.items():
        for init in (ROOT / folder).rglob("__init__.py"):
            rel = init.parent.relative_to(ROOT / folder).parts
            out.add(".".join((name, *rel)))
    return out


def test_every_package_folder_is_in_the_distribution():
    """pyproject lists each package (package-dir maps the folders, so find cannot): a new sub-package left
    out of the list would be missing from an installed wheel."""
    conf = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    assert conf["package-dir"] == {v: k for k, v in FOLDERS.items()}
    assert set(conf["packages"]) == _packages_on_disk()


def test_no_module_imports_a_folder_name_as_a_top_level_package():
    """Every import of the project's own code goes through `armbridge` (a plain checkout also has the
    folders on sys.path, so a stray `import bridge...` would work here and fail once installed)."""
    bad = []
    for folder in list(FOLDERS) + ["tests", "bench"]:
        for path in (ROOT / folder).rglob("*.py"):
            if path.name == "armlink.py":
                continue
            for node in ast.walk(ast.parse(path.read_text(), str(path))):
                names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                         else [node.module or ""] if isinstance(node, ast.ImportFrom) and not node.level else [])
                bad += [f"{path.relative_to(ROOT)}:{node.lineno} {n}" for n in names
                        if n.split(".")[0] in FOLDERS]
    assert bad == []


def test_every_module_imports_from_outside_the_checkout(tmp_path):
    """From a folder that is not the checkout (as an installed user runs it), every module of the
    namespace imports, and none of them pulls in a top-level `bridge`, `drivers` or `firmware_sim`."""
    code = (
        "import importlib, pkgutil, sys\n"
        "import armbridge\n"
        "names = [m.name for m in pkgutil.walk_packages(armbridge.__path__, 'armbridge.')]\n"
        "names += [m.name for p in ('drivers', 'firmware_sim') for m in pkgutil.walk_packages("
        "importlib.import_module('armbridge.' + p).__path__, f'armbridge.{p}.')]\n"
        "for n in sorted(set(names)):\n"
        "    importlib.import_module(n)\n"
        "bad = [m for m in sys.modules if m.split('.')[0] in ('bridge', 'drivers', 'firmware_sim')]\n"
        "assert not bad, bad\n"
        "print(len(set(names)))\n")
    r = subprocess.run([sys.executable, "-I", "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    assert int(r.stdout.split()[-1]) > 40
