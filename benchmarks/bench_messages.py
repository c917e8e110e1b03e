"""Wire-message cost and agent start-up, this tree against another revision, alternating in one run.

    python benchmarks/bench_messages.py --before REV [--rounds 5] [--out benchmarks/results/messages.json]

Each round measures both trees in fresh interpreters, one after the other:
- decode and encode of the per-step messages (µs per message, best of 5 batches of 5000), with
  the payloads the runtime sends: an observation, an action, and an aggregate with the taps of
  the flocking sGGNN (K = 2 of a 128-wide encoder output and a 50-wide GGNN output);
- the agent process's imports (``import agent.main, swarm_runtime.nodes.agent``): wall
  time, and RSS and anonymous (private) memory after them.

Medians over rounds, and after/before ratios, go to the JSON. The revision is checked out with
``git worktree`` in a temporary folder and removed afterwards.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from revisions import revision_tree, short_commit  # this folder: run as a script

ROOT = Path(__file__).resolve().parents[1]

MEASURE = r"""
import json, time, timeit
import numpy as np
from swarm_runtime.comm.messages import (
    ActionMsg, AggregateMsg, ObservationMsg, array_to_bytes, decode, encode_fields,
)
rng = np.random.default_rng(0)
taps = [array_to_bytes(rng.normal(size=(2, 128))), array_to_bytes(rng.normal(size=(2, 50)))]
fields = {
    "obs": (ObservationMsg, dict(episode=0, step=7, features=rng.normal(size=10).tolist(),
            neighbours=list(range(9)), distances=rng.uniform(0, 4, 9).tolist(), sent_at=time.time())),
    "act": (ActionMsg, dict(episode=0, step=7, agent=3, action=[0.1, -0.2], heard=9, expected=9,
            ages=[0] * 9, token="0f" * 16)),
    "agg": (AggregateMsg, dict(episode=0, step=7, sender=3, degree=9, taps=taps, sent_at=time.time())),
}
out = {}
for name, (kind, f) in fields.items():
    payload = encode_fields(kind, **f)
    assert decode(payload, kind).step == 7
    n = 5000
    best = lambda call: min(timeit.repeat(call, number=n, repeat=5)) / n * 1e6
    out[f"decode_{name}_us"] = best(lambda: decode(payload, kind))
    out[f"encode_{name}_us"] = best(lambda: encode_fields(kind, **f))
print(json.dumps(out))
"""

IMPORTS = r"""
import time
started = time.perf_counter()
import agent.main, swarm_runtime.nodes.agent
seconds = time.perf_counter() - started
status = dict(line.split(":", 1) for line in open("/proc/self/status"))
kb = lambda key: float(status[key].split()[0])
import json
print(json.dumps({"import_s": seconds, "rss_mb": kb("VmRSS") / 1024, "private_mb": kb("RssAnon") / 1024}))
"""


def run(tree: Path, code: str) -> dict[str, float]:
    env = {**os.environ, "PYTHONPATH": str(tree), "PYTHONDONTWRITEBYTECODE": "1"}
    started = time.perf_counter()
    done = subprocess.run(
        [sys.executable, "-c", code], env=env, cwd=tree, capture_output=True, text=True, check=True
    )
    result: dict[str, float] = json.loads(done.stdout.strip().splitlines()[-1])
    result["process_s"] = time.perf_counter() - started
    return result


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--before", required=True, help="git revision to compare against")
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "messages.json")
    args = parser.parse_args()
    with (
        tempfile.TemporaryDirectory() as scratch,
        revision_tree(args.before, Path(scratch) / "before") as before,
    ):
        rows: dict[str, list[dict[str, float]]] = {"before": [], "after": []}
        for r in range(args.rounds):
            for label, tree in (("before", before), ("after", ROOT)):
                row = {**run(tree, MEASURE), **run(tree, IMPORTS)}
                rows[label].append(row)
                print(f"round {r + 1} {label}: " + ", ".join(f"{k} {v:.3g}" for k, v in row.items()))
    medians = {label: {k: statistics.median(r[k] for r in rs) for k in rs[0]} for label, rs in rows.items()}
    ratios = {k: medians["after"][k] / medians["before"][k] for k in medians["after"]}
    commit = short_commit()
    document = {
        "what": "wire-message decode/encode (µs per message) and agent import cost, alternating in one run",
        "before": short_commit(args.before),
        "after": f"working tree at {commit}",
        "rounds": args.rounds,
        "median": medians,
        "after_over_before": ratios,
        "machine": f"{os.cpu_count()} cores",
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(document, indent=2) + "\n")
    for key, ratio in ratios.items():
        was, now = medians["before"][key], medians["after"][key]
        print(f"{key:18s} before {was:9.3f}  after {now:9.3f}  ×{ratio:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
