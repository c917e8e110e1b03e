"""Check that a shipped report regenerates: rerun its own command and compare the rerun's rows of
``results.csv`` with the report's rows of the same name.

    python reports/regenerate.py REPORT [REPORT …] [--trajectories K] [--workers W] [--keep DIR]

REPORT is a folder of ``reports/`` (``flocking_three_arms``, ``delay_sweep``, …). An evaluation
report (``summary.json`` with its ``command``) is rerun with ``swarm eval`` and a sweep report
(``sweep.json``, its spec) with the sweep's engine, on the first ``K`` trajectories of every
condition (the whole report: every set and condition of its command). With ``K`` at least the
report's own count every row must be identical, string for string. With fewer, the initial
states are the report's (they are drawn per trajectory), but a model rolls out all of a
condition's trajectories as one float32 batch, whose sums round by batch size: then every flag
and name must match and a number may differ by ``--tolerance`` (relative).

The models are the report's own. A path under ``models/`` is read from the git commit that last
wrote the report's ``summary.json``, its command (earlier reports were made with earlier shipped
models); a
``runs/campaign/ARM_seedS/model.safetensors`` path is used where the campaign folder is, else the
shipped copy of that arm (``models/ship.py``); a sweep's models are found by their SHA-256.

Prints, per report, how many rows were compared, how many are identical and the largest relative
difference of the others (rows that differ otherwise are listed); exits 1 when one differs beyond
that, or a model cannot be found. ``--keep DIR`` keeps the reruns. A report written before a
commit that changed a default of its task's config (``DEFAULTS_CHANGED``) is rerun with the
setting it was made with.
"""

from __future__ import annotations

import argparse
import csv
import fnmatch
import functools
import hashlib
import json
import math
import shlex
import subprocess
import sys
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "models"))

from ship import ARMS, shipped_stem  # noqa: E402 - models/ship.py, after the path fix

from swarm_runtime.evaluation.sweep import file_sha256  # noqa: E402 - after the path fix

ROW_KEY = ("controller", "seed", "condition_key", "trajectory")
"""Columns that name an evaluation row; a sweep row is named by every column up to its metrics."""


def git(*args: str) -> str:
    return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True, check=True).stdout


def git_blob(revision: str) -> bytes:
    """A file's bytes as git holds them (``COMMIT:PATH`` or a blob id)."""
    return subprocess.run(
        ["git", "cat-file", "blob", revision], cwd=ROOT, capture_output=True, check=True
    ).stdout


def report_commit(report: Path) -> str:
    """The commit that last wrote the report's summary (its command, and so the models it names):
    a report rerun with its rows unchanged has the results.csv of an older commit, whose models/
    may have been other files."""
    return git("log", "-1", "--format=%H", "--", str((report / "summary.json").relative_to(ROOT))).strip()


DEFAULTS_CHANGED: tuple[tuple[str, str, tuple[str, ...]], ...] = (
    ("c53cffe06509391909e34a2a5c6922adea83b485", "motion", ("deadlock_release_s=0",)),
    ("439c4297723c2d28d3ef981d917a16914be8c8d1", "motion", ("raster_shortest=false",)),
)
"""(commit, task, settings) for each commit that changed a default of a task's config: a report
of that task written before the commit is rerun with the settings it was made with (the robots
that gave way came back at once; the RRT path even where the raster's was shorter)."""


def settings_made_with(task: str, predates: Callable[[str], bool]) -> list[str]:
    """``--set`` arguments restoring the defaults a report of ``task`` was made with;
    ``predates(commit)``: whether the report was written before that commit."""
    return [
        word
        for commit, changed, settings in DEFAULTS_CHANGED
        if changed == task and predates(commit)
        for setting in settings
        for word in ("--set", setting)
    ]


def written_before(report_commit: str) -> Callable[[str], bool]:
    """Whether a change came after ``report_commit`` (it is not among the report's ancestors)."""

    def predates(change: str) -> bool:
        if not report_commit:  # never committed: made with today's code
            return False
        ancestor = subprocess.run(
            ["git", "merge-base", "--is-ancestor", change, report_commit], cwd=ROOT, capture_output=True
        )
        return ancestor.returncode != 0

    return predates


def models_at(commit: str, pattern: str, into: Path) -> list[Path]:
    """The files under ``models/`` matching ``pattern`` as they were at ``commit``, copied into ``into``."""
    names = git("ls-tree", "--name-only", commit, "models/").split()
    found = []
    for name in sorted(n for n in names if fnmatch.fnmatch(n, pattern)):
        target = into / commit[:10] / name
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_bytes(git_blob(f"{commit}:{name}"))
        found.append(target)
    return found


def campaign_models(pattern: str) -> list[Path]:
    """``runs/campaign/ARM_seed*/model.safetensors``: the campaign's files, else their shipped copies."""
    here = sorted(ROOT.glob(pattern))
    if here:
        return here
    arm_part = Path(pattern).parent.name  # ARM_seed* or ARM_seedS
    arm, _, seed = arm_part.rpartition("_seed")
    seeds = (0, 1, 2) if seed == "*" else (int(seed),)
    return [ROOT / "models" / f"{shipped_stem(arm, s)}.safetensors" for s in seeds] if arm in ARMS else []


def eval_argv(report: Path, trajectories: int, out: Path, scratch: Path, extra: list[str]) -> list[str]:
    """The report's ``swarm eval`` command with its models found, K trajectories, ``out`` and the
    ``extra`` arguments (``--workers``: the results must not depend on them; the ``--set``s of
    :func:`settings_made_with`)."""
    command = json.loads((report / "summary.json").read_text())["command"]
    words = shlex.split(command)[1:]  # without "swarm"
    commit = report_commit(report)
    argv: list[str] = []
    skip_next = False
    for i, word in enumerate(words):
        if skip_next:
            skip_next = False
            continue
        if word in ("--trajectories", "--out"):
            skip_next = True
            continue
        if word in ("--animate", "--quiet", "--json"):
            continue
        if i > 0 and words[i - 1] == "--model":
            name, _, pattern = word.rpartition("=")
            if pattern.startswith("models/"):
                files = models_at(commit, pattern, scratch)
            else:
                files = campaign_models(pattern)
            if not files:
                raise SystemExit(f"{report.name}: no model file for {word}")
            argv[-1:] = [a for f in files for a in ("--model", f"{name}={f}")]
            continue
        argv.append(word)
    if "--no-measure" not in argv:
        argv.append("--no-measure")  # the rows do not depend on the measurement
    return [*argv, *extra, "--trajectories", str(trajectories), "--quiet", "--out", str(out)]


@functools.cache
def history_models() -> dict[str, tuple[str, str]]:
    """Every model file ever committed under ``models/``: its SHA-256 → (blob id, file name), each
    distinct blob read once."""
    found: dict[str, tuple[str, str]] = {}
    seen: set[str] = set()
    for commit in git("log", "--format=%H", "--", "models/").split():
        for line in git("ls-tree", commit, "models/").splitlines():
            info, name = line.split("\t", 1)
            blob = info.split()[2]
            if name.endswith(".safetensors") and blob not in seen:
                seen.add(blob)
                found.setdefault(hashlib.sha256(git_blob(blob)).hexdigest(), (blob, Path(name).name))
    return found


def model_by_sha(digest: str, hint: Path, scratch: Path) -> Path:
    """A model file with SHA-256 ``digest``: at ``hint``, shipped now, or in the history of models/."""
    for candidate in [hint, *sorted((ROOT / "models").glob("*.safetensors"))]:
        if candidate.is_file() and file_sha256(candidate) == digest:
            return candidate
    if digest not in history_models():
        raise SystemExit(f"no model with SHA-256 {digest[:12]}… (was {hint})")
    blob, name = history_models()[digest]
    target = scratch / digest[:12] / name
    target.parent.mkdir(parents=True, exist_ok=True)
    target.write_bytes(git_blob(blob))
    return target


def rerun_sweep(report: Path, trajectories: int, out: Path, scratch: Path) -> None:
    import torch

    from swarm_runtime.evaluation.sweep import SweepSpec, run_delay_sweep

    torch.set_num_threads(1)  # as the reports were made (--threads 1): float32 sums in one order
    spec = SweepSpec.model_validate_json((report / "sweep.json").read_text())
    models = [
        m.model_copy(update={"path": str(model_by_sha(m.sha256, Path(m.path), scratch))}) for m in spec.models
    ]
    rerun = spec.model_copy(update={"models": models, "trajectories": trajectories})
    run_delay_sweep(rerun, out, workers=2, progress=False)


def rows(path: Path) -> list[dict[str, str]]:
    with path.open() as handle:
        return list(csv.DictReader(handle))


def new_columns(report: Path, rerun: Path) -> list[str]:
    """Columns the rerun writes that the report has not (added since it was made)."""
    mine, theirs = rows(rerun / "results.csv")[:1], rows(report / "results.csv")[:1]
    return [c for c in (mine[0] if mine else {}) if theirs and c not in theirs[0]]


def without_settings(condition_key: str, fields: list[str]) -> str:
    """A condition's name without the ``, FIELD=VALUE`` parts of ``fields`` (a rerun with the
    settings a report was made with names them; the report, made with them as defaults, did not)."""
    parts = condition_key.split(", ")
    return ", ".join(p for p in parts if p.partition("=")[0] not in fields or "=" not in p)


def compare(report: Path, rerun: Path, settings: Sequence[str] = ()) -> tuple[int, int, float, list[str]]:
    """Each rerun row against the report's row of the same name, on the report's columns: (rows
    compared, rows identical, the largest relative difference of a number, the rows that differ
    otherwise or are missing). ``settings``: the fields the rerun set as the report's defaults."""
    added = set(new_columns(report, rerun))
    mine = [{k: v for k, v in row.items() if k not in added} for row in rows(rerun / "results.csv")]
    if settings:
        for row in mine:
            for column in ("condition_key", "condition"):
                if column in row:
                    row[column] = without_settings(row[column], list(settings))
    theirs = rows(report / "results.csv")
    if not mine:
        return 0, 0, 0.0, ["the rerun wrote no rows"]
    columns = list(mine[0])
    if "condition_key" in columns:
        key = list(ROW_KEY)
    else:  # a sweep's row is named by its grid coordinates, the columns before its metrics
        key = columns[: next(i for i, k in enumerate(columns) if k.endswith("error"))]
    reference = {tuple(r[k] for k in key): r for r in theirs}
    identical, largest, mismatched = 0, 0.0, []
    for row in mine:
        name = tuple(row[k] for k in key)
        if name not in reference:
            mismatched.append(f"{name}: not in the report")
            continue
        if row == reference[name]:
            identical += 1
            continue
        for column, value in row.items():
            other = reference[name].get(column)
            if value == other:
                continue
            try:
                a, b = float(value), float(other or "nan")
            except ValueError:
                mismatched.append(f"{name}: {column} is {value!r}, the report's {other!r}")
                break
            largest = max(largest, abs(a - b) / max(abs(b), 1e-12))
    return len(mine), identical, largest, mismatched


def verdict_line(
    name: str, compared: int, identical: int, largest: float, mismatched: int, allowed: float = math.inf
) -> str:
    """What one comparison found, in one line (the other rows are named only when there are some,
    and a difference beyond the ``allowed`` one is said to be)."""
    if mismatched:
        return f"{name}: {mismatched} of {compared} rows differ beyond their numbers"
    if identical == compared:
        return f"{name}: {identical} of {compared} rows identical"
    beyond = f", more than the {allowed:g} allowed" if largest > allowed else ""
    return (
        f"{name}: {identical} of {compared} rows identical; the others differ in no flag and in "
        f"numbers by at most {largest:.2g} (relative){beyond}"
    )


def _report_trajectories(report: Path) -> int:
    document = report / ("sweep.json" if (report / "sweep.json").is_file() else "summary.json")
    return int(json.loads(document.read_text())["trajectories"])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("reports", nargs="+", help="folders of reports/ (names or paths)")
    parser.add_argument("--trajectories", type=int, default=2, help="trajectories per condition rerun")
    parser.add_argument("--keep", type=Path, default=None, help="keep the reruns in this folder")
    parser.add_argument(
        "--workers", type=int, default=None, help="an evaluation's processes (default: its command's)"
    )
    parser.add_argument(
        "--tolerance",
        type=float,
        default=1e-4,
        help="largest relative difference of a number allowed with fewer trajectories than the report's "
        "(a model's trajectories are one float32 batch, whose sums round by batch size); with as many: 0",
    )
    args = parser.parse_args(argv)
    from swarm_runtime.cli import main as swarm

    failed = False
    with tempfile.TemporaryDirectory() as tmp:
        where = args.keep or Path(tmp)
        for name in args.reports:
            report = (ROOT / "reports" / name) if not Path(name).is_dir() else Path(name).resolve()
            out, scratch = where / report.name, Path(tmp) / "models" / report.name
            restored: list[str] = []
            if (report / "sweep.json").is_file():
                rerun_sweep(report, args.trajectories, out, scratch)
            else:
                task = json.loads((report / "summary.json").read_text())["task"]
                restored = settings_made_with(task, written_before(report_commit(report)))
                extra = ["--workers", str(args.workers)] if args.workers is not None else []
                code = swarm(eval_argv(report, args.trajectories, out, scratch, [*extra, *restored]))
                if code != 0:
                    print(f"{report.name}: swarm eval exited {code}")
                    failed = True
                    continue
            fields = [setting.partition("=")[0] for setting in restored[1::2]]
            compared, identical, largest, mismatched = compare(report, out, fields)
            allowed = 0.0 if args.trajectories >= _report_trajectories(report) else args.tolerance
            failed |= compared == 0 or bool(mismatched) or largest > allowed
            print(verdict_line(report.name, compared, identical, largest, len(mismatched), allowed))
            for line in mismatched[:5]:
                print(f"  {line}")
            if added := new_columns(report, out):
                print(f"  compared on the report's columns; added since: {', '.join(added)}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
