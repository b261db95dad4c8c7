"""The long fuzzing campaign: the hypothesis properties with a big budget, then each atheris target.

    .venv/bin/python bench/fuzz_campaign.py                       # 20000 examples, 100000 atheris runs
    .venv/bin/python bench/fuzz_campaign.py --examples 5000 --atheris-runs 20000 --seed 3
    .venv/bin/python bench/fuzz_campaign.py --no-atheris --known-bugs

Prints, per stage, the wall time and the outcome; exits 1 if any stage found a failure. Failing inputs
are shown by pytest (hypothesis prints the shrunk example) or written by libFuzzer as crash-* files in
--artifacts. What the properties are: docs/fuzzing.md.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
TARGETS = ("link", "signed", "config", "sim", "mcap")


def run(cmd: list[str], env: dict, cwd: Path) -> tuple[int, float, str]:
    t0 = time.monotonic()
    p = subprocess.run(cmd, env=env, cwd=cwd, capture_output=True, text=True)
    return p.returncode, time.monotonic() - t0, p.stdout + p.stderr


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--examples", type=int, default=20000, help="ARMBRIDGE_FUZZ_EXAMPLES (default %(default)s)")
    ap.add_argument("--seed", type=int, help="ARMBRIDGE_FUZZ_SEED: a different reproducible input sequence")
    ap.add_argument("--known-bugs", action="store_true", help="also generate inputs of already pinned bugs")
    ap.add_argument("--atheris-runs", type=int, default=100000, help="libFuzzer runs per target")
    ap.add_argument("--no-atheris", action="store_true")
    ap.add_argument("--artifacts", type=Path, default=REPO / "fuzz-artifacts", help="crash inputs go here")
    ap.add_argument("-k", help="pytest -k expression (a subset of the properties)")
    args = ap.parse_args(argv)

    env = dict(os.environ, ARMBRIDGE_FUZZ_EXAMPLES=str(args.examples))
    if args.seed is not None:
        env["ARMBRIDGE_FUZZ_SEED"] = str(args.seed)
    if args.known_bugs:
        env["ARMBRIDGE_FUZZ_KNOWN_BUGS"] = "1"
    failed = False
    cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-p", "no:logging",
           str(REPO / "tests" / "test_fuzz.py")] + (["-k", args.k] if args.k else [])
    rc, dt, out = run(cmd, env, REPO)
    tail = [line for line in out.splitlines() if line.strip()][-1:]
    print(f"hypothesis  examples={args.examples:<7} {dt:8.1f} s  rc={rc}  {tail[0] if tail else ''}")
    if rc != 0:
        failed = True
        print(out[-6000:])

    if not args.no_atheris:
        if importlib.util.find_spec("atheris") is None:
            print("atheris     not installed (pip install atheris): skipped")
        else:
            args.artifacts.mkdir(parents=True, exist_ok=True)
            for target in TARGETS:
                cmd = [sys.executable, str(REPO / "tests" / "fuzz_atheris.py"), target,
                       f"-atheris_runs={args.atheris_runs}", f"-artifact_prefix={args.artifacts}/{target}-"]
                rc, dt, out = run(cmd, env, REPO)
                last = [line for line in out.splitlines() if line.startswith(("Done", "#"))][-1:]
                print(f"atheris     {target:<7} runs={args.atheris_runs:<7} {dt:8.1f} s  rc={rc}  "
                      f"{last[0] if last else ''}")
                if rc != 0:
                    failed = True
                    print(out[-4000:])
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
