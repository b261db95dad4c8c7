"""Fixtures shared by more than one test module."""

from __future__ import annotations

import pytest


@pytest.fixture(scope="session")
def demo_run(tmp_path_factory):
    """One full `armbridge demo` run (no --config: the built-in defaults), read back with the reference
    reader: (stdout, tests.e2e.Rec). Shared by tests/test_daemon_e2e.py and tests/test_interop.py."""
    from tests.e2e import run_demo

    return run_demo(tmp_path_factory.mktemp("demo"))
