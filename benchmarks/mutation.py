"""How strong the unit tests are where the rules live: a mutation score per module (JSON in
benchmarks/results/mutation.json).

mutmut (``pip install -e .[mutation]``) changes one thing at a time in the modules
``[tool.mutmut] source_paths`` names in pyproject.toml (the protocol cores, the links and their
impairment, the stability certificate and regularizer, the statistics): an operator, a constant,
a condition, a returned value. Each such mutant is run against the unit tests that cover the
mutated function; a mutant is *killed* when a test fails (or it hangs: a timeout), and it
*survives* when every test passes, which means no test pins that line down. Score =
killed / (mutants − equivalent), per module and in all. A survivor that cannot be told apart
from the original by any input (an *equivalent* mutant) is named with its reason in
benchmarks/mutation_equivalent.json, never just dropped.

mutmut works on a copy: this script runs it in a scratch folder of the tracked files (so the
checkout stays clean, and a run never mutates the files being edited) and keeps nothing but the
JSON (``--keep DIR`` keeps the scratch folder, for ``mutmut show NAME`` there).

    python benchmarks/mutation.py [--only swarm_runtime/protocol/hosts.py …] [--keep DIR] [--jobs 1]
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
import tomllib
from collections import Counter, defaultdict
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results" / "mutation.json"
EQUIVALENT = ROOT / "benchmarks" / "mutation_equivalent.json"
KILLED = {"killed", "timeout"}
"""A mutant that makes a test fail, or that hangs until the timeout, is caught."""
LINE = re.compile(r"^\s*(?P<name>[\w.ǁ]+__mutmut_\d+): (?P<status>[\w ]+)$")


def module_of(mutant: str) -> str:
    """``swarm_runtime.protocol.hosts.xǁLaunchEventsǁtake__mutmut_9`` → ``swarm_runtime.protocol.hosts``."""
    parts = mutant.split(".")
    while parts and ("ǁ" in parts[-1] or "__mutmut_" in parts[-1]):
        parts.pop()
    return ".".join(parts)


def scratch_copy(target: Path, only: list[str], tests: list[str]) -> None:
    """The tracked files into ``target``, with the mutmut config narrowed to ``only`` and its
    test selection to ``tests`` if given."""
    files = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True).stdout
    for name in files.decode().split("\0"):
        if name and (ROOT / name).is_file():
            (target / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ROOT / name, target / name)
    if only:
        text = (target / "pyproject.toml").read_text()
        paths = ", ".join(json.dumps(p) for p in only)
        text = re.sub(r"(?m)^source_paths = \[[^\]]*\]", f"source_paths = [{paths}]", text)
        (target / "pyproject.toml").write_text(text)
    if tests:
        text = (target / "pyproject.toml").read_text()
        selection = ", ".join(json.dumps(t) for t in tests)
        text = re.sub(
            r"(?m)^pytest_add_cli_args_test_selection = \[[^\]]*\]",
            f"pytest_add_cli_args_test_selection = [{selection}]",
            text,
        )
        (target / "pyproject.toml").write_text(text)


def statuses(folder: Path) -> dict[str, str]:
    """Every mutant's status, from ``mutmut results --all true``."""
    done = subprocess.run(
        [sys.executable, "-m", "mutmut", "results", "--all", "true"],
        cwd=folder,
        capture_output=True,
        text=True,
        check=True,
    )
    found = {}
    for line in done.stdout.splitlines():
        match = LINE.match(line)
        if match:
            found[match["name"]] = match["status"].strip()
    return found


def diff_of(folder: Path, mutant: str) -> str:
    shown = subprocess.run(
        [sys.executable, "-m", "mutmut", "show", mutant], cwd=folder, capture_output=True, text=True
    )
    return "\n".join(line for line in shown.stdout.splitlines() if line.startswith(("-", "+")) and
                     not line.startswith(("---", "+++")))  # fmt: skip


def counts_of(counts: Counter[str]) -> dict[str, int]:
    return {k: counts[k] for k in ("mutants", "killed", "equivalent")}


def summary(found: dict[str, str], equivalent: dict[str, str], folder: Path, diffs: bool) -> dict[str, Any]:
    per_module: dict[str, Counter[str]] = defaultdict(Counter)
    survivors = []
    for name, status in sorted(found.items()):
        module = module_of(name)
        caught = status in KILLED
        per_module[module]["mutants"] += 1
        per_module[module]["killed"] += caught
        if not caught:
            reason = equivalent.get(name)
            per_module[module]["equivalent"] += reason is not None
            survivor = {"mutant": name, "status": status, "equivalent": reason}
            survivors.append({**survivor, "diff": diff_of(folder, name)} if diffs else survivor)

    def score(counts: Counter[str]) -> float | None:
        judged = counts["mutants"] - counts["equivalent"]
        return round(counts["killed"] / judged, 4) if judged else None

    total: Counter[str] = sum(per_module.values(), Counter())
    return {
        "modules": {m: {**counts_of(c), "score": score(c)} for m, c in sorted(per_module.items())},
        "total": {**counts_of(total), "score": score(total)},
        "survivors": survivors,
    }


def _covers(source_path: str, module: str) -> bool:
    """Whether mutating ``source_path`` (a file or a folder) measures ``module`` (a dotted name)."""
    dotted = source_path.removesuffix(".py").strip("/").replace("/", ".")
    return module == dotted or module.startswith(dotted + ".")


def merge(parts: list[Path], out: Path) -> int:
    """One result of several runs (the slow stability tests may run apart). A module measured by a
    later run replaces the earlier run's figures and survivors for it (a re-run after new tests)."""
    runs = [json.loads(p.read_text()) for p in parts]
    modules: dict[str, dict[str, Any]] = {}
    owner: dict[str, int] = {}
    for index, run in enumerate(runs):
        for module, counts in run["modules"].items():
            modules[module], owner[module] = counts, index

    survivors = [
        s for i, r in enumerate(runs) for s in r["survivors"] if owner.get(module_of(s["mutant"])) == i
    ]
    total: Counter[str] = Counter()
    for counts in modules.values():
        total.update({k: counts[k] for k in ("mutants", "killed", "equivalent")})
    judged = total["mutants"] - total["equivalent"]
    entries = []  # each input's runs (a merged input lists several), with the modules each still holds
    for i, run in enumerate(runs):
        for entry in run.get("runs") or [run]:
            covered = entry.get("modules") or [
                m for m in run["modules"] if any(_covers(path, m) for path in entry["source_paths"])
            ]
            held = sorted(m for m in covered if owner.get(m) == i)
            if held:
                fields = {k: entry[k] for k in ("commit", "source_paths", "seconds")}
                fields["tests"] = entry.get("tests", run["tests"])
                entries.append({**fields, "modules": held})
    merged = {
        **{k: runs[0][k] for k in ("what", "score", "tests")},
        "runs": entries,
        "modules": dict(sorted(modules.items())),
        "total": {**counts_of(total), "score": round(total["killed"] / judged, 4) if judged else None},
        "survivors": survivors,
    }
    out.write_text(json.dumps(merged, indent=2, ensure_ascii=False) + "\n")
    print(f"{total['killed']}/{total['mutants']} killed, {total['equivalent']} equivalent, "
          f"score {merged['total']['score']} ({out})")  # fmt: skip
    return 0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--only", action="append", default=[], metavar="PATH",
                        help="mutate these paths only (default: [tool.mutmut] source_paths); with "
                             "--from, summarize only their mutants")  # fmt: skip
    parser.add_argument("--tests", nargs="+", default=[], metavar="PATH",
                        help="run only these tests against the mutants (default: [tool.mutmut]'s selection); "
                             "fewer tests kill fewer mutants, so the score is a lower bound")  # fmt: skip
    parser.add_argument("--keep", type=Path, default=None, metavar="DIR", help="run in DIR and keep it")
    parser.add_argument("--jobs", type=int, default=1, help="mutants tested at once (mutmut --max-children)")
    parser.add_argument("--diffs", action="store_true", help="each survivor's diff in the JSON (slow)")
    parser.add_argument("--from", dest="done", type=Path, default=None, metavar="DIR",
                        help="summarize the run kept in DIR (--keep) instead of running again")  # fmt: skip
    parser.add_argument("--merge", nargs="+", type=Path, default=None, metavar="JSON",
                        help="combine results of runs on disjoint paths into --out, and stop")  # fmt: skip
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()
    if args.merge:
        return merge(args.merge, args.out)
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["mutmut"]
    # the commit the copy is made of (a run takes minutes; the checkout may move on meanwhile)
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True)
    folder = args.done or args.keep or Path(tempfile.mkdtemp(prefix="mutation-"))
    folder.mkdir(parents=True, exist_ok=True)
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}  # the copy's code, not a checkout's
    # mutmut forks a child per mutant: a torch (OpenMP) thread pool started before the fork can
    # deadlock the child, which then sits idle until killed; one thread has no pool to deadlock
    env.update(OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    seconds = None
    try:
        if args.done is None:
            scratch_copy(folder, args.only, args.tests)
            log = (folder / "mutmut.log").open("w")  # mutmut's own account, for a run that fails
            started = time.monotonic()
            subprocess.run([sys.executable, "-m", "mutmut", "run", "--max-children", str(args.jobs)],
                           cwd=folder, env=env, check=True, stdout=log, stderr=subprocess.STDOUT)  # fmt: skip
            seconds = round(time.monotonic() - started, 1)
        equivalent = json.loads(EQUIVALENT.read_text()) if EQUIVALENT.is_file() else {}
        found = statuses(folder)
        if args.done is not None and args.only:
            # A kept run summarized for some of its modules only (one whose other modules it did
            # not finish): the mutants of the paths given.
            wanted = {p.removesuffix(".py").replace("/", ".") for p in args.only}
            found = {name: status for name, status in found.items() if module_of(name) in wanted}
        result = summary(found, equivalent, folder, args.diffs)
    finally:
        if args.keep is None and args.done is None:
            shutil.rmtree(folder, ignore_errors=True)
    result = {
        "what": "mutation score of the unit tests (benchmarks/mutation.py)",
        "score": "killed / (mutants − equivalent); killed includes timeouts",
        "commit": commit.stdout.strip(),
        "source_paths": args.only or config["source_paths"],
        "tests": args.tests or config["pytest_add_cli_args_test_selection"],
        "seconds": seconds,
        **result,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2, ensure_ascii=False) + "\n")
    for module, counts in result["modules"].items():
        print(f"{module:45s} {counts['killed']:4d}/{counts['mutants']:4d} killed, "
              f"{counts['equivalent']:3d} equivalent, score {counts['score']}")  # fmt: skip
    total = result["total"]
    print(f"{'all':45s} {total['killed']:4d}/{total['mutants']:4d} killed, score {total['score']} "
          f"({len(result['survivors'])} survivors; {args.out})")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
