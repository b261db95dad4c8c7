"""Fixtures shared by more than one test module."""

from __future__ import annotations

import compileall
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def pytest_sessionstart(session):
    """Byte-compile the package once. Where the environment forbids writing bytecode on import
    (PYTHONDONTWRITEBYTECODE, as on the CI machines), every process a test starts (simulator, daemon,
    `armbridge arm`, the recorder process) would otherwise compile armbridge from source: 0.56 s for the
    generated dialect alone on a quiet machine, over 1.5 s under load, inside the timed start-up of the
    scenarios. Existing bytecode is read whatever that variable says; compileall writes it regardless."""
    for folder in ("bridge", "drivers", "firmware_sim"):
        compileall.compile_dir(ROOT / folder, quiet=1)
    # ... and compile the numba kernels once (numba caches them on disk): on a clean checkout the first
    # compile takes ~15-20 s, which otherwise lands inside the first timed scenario of the run (its
    # simulator and daemon compiling side by side while the scenario's clock runs)
    from armbridge import synergy
    from armbridge.firmware_sim import dynamics

    synergy.warmup()
    dynamics.warmup()
    try:
        from armbridge.firmware_sim import mujoco_plant
        mujoco_plant.warmup()
    except ImportError:  # the mujoco extra is not installed: its tests skip
        pass


@pytest.fixture(scope="session")
def demo_run(tmp_path_factory):
    """One full `armbridge demo` run (no --config: the built-in defaults), read back with the reference
    reader: (stdout, tests.e2e.Rec). Shared by tests/test_daemon_e2e.py and tests/test_interop.py."""
    from tests.e2e import run_demo

    return run_demo(tmp_path_factory.mktemp("demo"))
