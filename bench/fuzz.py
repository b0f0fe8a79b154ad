"""The fuzz tests of tests/unit/fuzz with many examples each, and their speed in cases per second.

    python bench/fuzz.py [--examples 5000] [--only marvelmind tlog ...]

Runs each ``tests/unit/fuzz/test_fuzz_<target>.py`` in its own pytest process with
``QUADLOCD_FUZZ_EXAMPLES`` set (fresh random cases on every run, unlike the derandomised CI share),
reads hypothesis' statistics, and prints per target the examples that passed, the seconds spent
generating and running them, and cases per second. Exits 1 if any target failed; hypothesis then
prints the falsifying example and a reproduction blob.
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine

ROOT = Path(__file__).resolve().parents[1]
FUZZ_DIR = ROOT / "tests" / "unit" / "fuzz"
_PASSING = re.compile(r"- during generate phase \(([\d.]+) seconds\):.*?- (\d+) passing examples", re.S)


def run_target(path: Path, examples: int) -> tuple[bool, int, float, str]:
    """(passed, passing examples, generate-phase seconds, pytest's output) of one fuzz file."""
    env = dict(os.environ, QUADLOCD_FUZZ_EXAMPLES=str(examples))
    out = subprocess.run(
        [sys.executable, "-m", "pytest", str(path), "-q", "-p", "no:cacheprovider", "--hypothesis-show-statistics",
         "-W", "ignore::DeprecationWarning"],
        cwd=ROOT, env=env, capture_output=True, text=True, check=False,
    )
    text = out.stdout + out.stderr
    phases = _PASSING.findall(text)
    return out.returncode == 0, sum(int(n) for _, n in phases), sum(float(s) for s, _ in phases), text


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--examples", type=int, default=5000, help="examples per test (default 5000)")
    parser.add_argument("--only", nargs="+", metavar="TARGET", help="targets to run, e.g. marvelmind tlog")
    args = parser.parse_args()
    targets = sorted(FUZZ_DIR.glob("test_fuzz_*.py"))
    if args.only:
        targets = [t for t in targets if t.stem.removeprefix("test_fuzz_") in args.only]
    print(f"machine: {machine()}; {args.examples} examples per test")
    print(f"{'target':<12} {'result':<7} {'cases':>8} {'seconds':>9} {'cases/s':>9}")
    failed = False
    for path in targets:
        ok, cases, seconds, text = run_target(path, args.examples)
        rate = cases / seconds if seconds > 0 else float("nan")
        name = path.stem.removeprefix("test_fuzz_")
        print(f"{name:<12} {'ok' if ok else 'FAILED':<7} {cases:>8} {seconds:>9.1f} {rate:>9.0f}", flush=True)
        if not ok:
            failed = True
            print(text[-6000:])
    sys.exit(1 if failed else 0)


if __name__ == "__main__":
    main()
