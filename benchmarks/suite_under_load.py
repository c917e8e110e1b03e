"""The test suite beside a parallel CPU load: does every test still fail only when its rule breaks?

Starts ``--burners`` processes that spin on the CPU (default: one per core, so the suite gets
about half the machine), runs pytest on ``--paths`` (default: the system and integration tests,
the ones with real processes and deadlines) ``--repeat`` times, and writes each round's outcome
to ``benchmarks/results/suite_under_load.json``: the tests that failed, the longest ones, and the
wall time beside the same rounds' load. A burner checks its parent every few milliseconds and
ends with it, whatever ended the benchmark. Exit code: 0 when every round passed, else 1.

    python benchmarks/suite_under_load.py [--burners 2] [--repeat 1] [--paths tests/system]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
import xml.etree.ElementTree as ElementTree
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from revisions import short_commit  # this folder: run as a script

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"

# Spins in slices of about a millisecond and leaves as soon as its parent is gone.
BURNER = "import os\nparent = os.getppid()\nwhile os.getppid() == parent:\n    sum(range(20000))\n"


@contextlib.contextmanager
def burners(count: int) -> Iterator[list[subprocess.Popen[bytes]]]:
    """``count`` CPU burners, each in its own process group, ended when the block exits."""
    started = [subprocess.Popen([sys.executable, "-c", BURNER], start_new_session=True) for _ in range(count)]
    try:
        yield started
    finally:
        for burner in started:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(burner.pid, signal.SIGKILL)
            burner.wait()


def outcomes(junit: Path) -> dict[str, Any]:
    """Failed tests and the ten longest, from pytest's JUnit XML."""
    cases = ElementTree.parse(junit).getroot().iter("testcase")
    rows = []
    for case in cases:
        name = f"{case.get('classname', '')}::{case.get('name', '')}"
        failed = any(child.tag in ("failure", "error") for child in case)
        rows.append((name, float(case.get("time", 0.0)), failed))
    return {
        "tests": len(rows),
        "failed": sorted(name for name, _, failed in rows if failed),
        "longest_s": {name: round(t, 2) for name, t, _ in sorted(rows, key=lambda r: -r[1])[:10]},
    }


def main() -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--burners", type=int, default=os.cpu_count() or 2, help="CPU burners beside the suite"
    )
    parser.add_argument("--repeat", type=int, default=1, help="rounds of the suite")
    parser.add_argument(
        "--paths", nargs="+", default=["tests/system", "tests/integration"], help="what pytest runs"
    )
    args = parser.parse_args()
    rounds = []
    with tempfile.TemporaryDirectory() as tmp:
        for index in range(args.repeat):
            junit = Path(tmp) / f"round_{index}.xml"
            command = [
                sys.executable,
                "-m",
                "pytest",
                "-q",
                "-p",
                "no:cacheprovider",
                f"--junitxml={junit}",
                *args.paths,
            ]
            with burners(args.burners):
                started = time.monotonic()
                done = subprocess.run(command, cwd=ROOT, check=False, capture_output=True, text=True)
                seconds = time.monotonic() - started
            found = outcomes(junit) if junit.is_file() else {"tests": 0, "failed": [], "longest_s": {}}
            rounds.append({"exit_code": done.returncode, "seconds": round(seconds, 1), **found})
            last = done.stdout.strip().splitlines()[-1:] or ["(no output)"]
            print(f"round {index}: exit {done.returncode} in {seconds:.0f} s: {last[0]}", file=sys.stderr)
    result = {
        "command": "python benchmarks/suite_under_load.py " + " ".join(sys.argv[1:]),
        "commit": short_commit(),
        "cores": os.cpu_count(),
        "burners": args.burners,
        "paths": args.paths,
        "rounds": rounds,
        "all_passed": all(r["exit_code"] == 0 for r in rounds),
    }
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "suite_under_load.json").write_text(json.dumps(result, indent=2) + "\n")
    return 0 if result["all_passed"] else 1


if __name__ == "__main__":
    sys.exit(main())
