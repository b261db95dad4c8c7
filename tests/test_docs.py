"""The docs stay true where a machine can tell: every referenced doc file exists, the README names every
subcommand, and every subcommand's help states its exit status."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

from armbridge.cli import SUBCOMMANDS

ROOT = Path(__file__).resolve().parents[1]
TEXT = ("*.py", "*.md", "*.xml", "*.toml", "*.service", "run")


def _texts():
    for pattern in TEXT:
        for p in ROOT.rglob(pattern):
            rel = p.relative_to(ROOT)
            if rel.parts[0] in (".venv", ".git", "build") or "egg-info" in str(rel) or not p.is_file() \
                    or rel == Path(__file__).resolve().relative_to(ROOT):
                continue
            yield rel, p.read_text(errors="replace")


def test_every_referenced_doc_file_exists():
    """A path like docs/NAME.md or logs/README.md named anywhere in the tree is a file (docs/link-budget.md
    was named in the dialect and never written)."""
    missing = set()
    for rel, text in _texts():
        for ref in re.findall(r"\b((?:docs|logs)/[A-Za-z0-9_.-]+\.md)\b", text):
            if not (ROOT / ref).is_file():
                missing.add(f"{rel}: {ref}")
    assert not missing, sorted(missing)


def test_readme_names_every_subcommand():
    readme = (ROOT / "README.md").read_text()
    assert [n for n in SUBCOMMANDS if f"`armbridge {n}" not in readme] == []


@pytest.mark.parametrize("name", [n for n in SUBCOMMANDS if n not in ("demo", "run", "calibrate", "selftest",
                                                                     "replay", "recover")])
def test_subcommand_help_states_its_exit_status(name):
    """--help of each command that has more than one way to fail says which exit status means what (README
    "Exit status"); arm and disarm describe themselves, not each other."""
    out = subprocess.run([sys.executable, "-m", "armbridge.cli", name, "--help"], capture_output=True, text=True,
                         timeout=60, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    text = " ".join(out.stdout.split())
    assert re.search(r"Exit 0 [^.]*?, (1 [^.]*, )?2 ", text), text[:400]
    if name in ("arm", "disarm"):
        assert f"Ask a running daemon to {name}" in text


def test_sim_help_explains_every_fault_switch():
    out = subprocess.run([sys.executable, "-m", "armbridge.cli", "sim", "--help"], capture_output=True, text=True,
                         timeout=60, cwd=ROOT)
    text = " ".join(out.stdout.split())
    for opt in ("--enc-stuck SLOT", "--enc-jump SLOT", "--stall SLOT"):
        after = text.rsplit(opt, 1)[1][:120]  # the option's entry, not the usage line
        assert "S1, S2, S3, E, W, S4" in after, (opt, after)
