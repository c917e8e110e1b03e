"""benchmarks/mutation.py's --merge: runs on disjoint paths add up, and a module re-measured by a
later run replaces the earlier figures and survivors for it (the results JSON must not keep both)."""

from __future__ import annotations

import json
from pathlib import Path

from benchmarks.mutation import merge

HEAD = {"what": "mutation score", "score": "killed / (mutants − equivalent)", "tests": ["tests/unit"]}


def run(
    commit: str, paths: list[str], modules: dict[str, tuple[int, int, int]], survivors: list[str]
) -> dict[str, object]:
    return {
        **HEAD,
        "commit": commit,
        "source_paths": paths,
        "seconds": 1.0,
        "modules": {m: {"mutants": a, "killed": k, "equivalent": e} for m, (a, k, e) in modules.items()},
        "survivors": [{"mutant": s, "status": "survived", "equivalent": None} for s in survivors],
    }


def test_a_later_run_of_a_module_replaces_the_earlier_one_and_its_survivors(tmp_path: Path) -> None:
    earlier = {
        **HEAD,
        "runs": [{"commit": "a1", "source_paths": ["pkg/protocol/"], "seconds": 9.0}],
        "modules": {
            "pkg.protocol.agent": {"mutants": 10, "killed": 7, "equivalent": 1},
            "pkg.protocol.sim": {"mutants": 5, "killed": 5, "equivalent": 0},
        },
        "survivors": [
            {"mutant": "pkg.protocol.agent.x_f__mutmut_1", "status": "survived", "equivalent": None},
            {"mutant": "pkg.protocol.agent.x_f__mutmut_2", "status": "survived", "equivalent": "why"},
            {"mutant": "pkg.protocol.agents_helper.x_g__mutmut_1", "status": "survived", "equivalent": None},
        ],
    }
    earlier["modules"]["pkg.protocol.agents_helper"] = {"mutants": 1, "killed": 0, "equivalent": 0}
    later = run("b2", ["pkg/protocol/agent.py"], {"pkg.protocol.agent": (10, 9, 1)}, [])
    other = run("c3", ["pkg/links.py"], {"pkg.links": (4, 3, 0)}, ["pkg.links.x_h__mutmut_4"])
    paths = []
    for i, part in enumerate((earlier, later, other)):
        paths.append(tmp_path / f"{i}.json")
        paths[-1].write_text(json.dumps(part))
    out = tmp_path / "merged.json"
    assert merge(paths, out) == 0
    merged = json.loads(out.read_text())
    assert merged["modules"]["pkg.protocol.agent"] == {"mutants": 10, "killed": 9, "equivalent": 1}
    # the agent's old survivors are gone; a module whose name only starts like it keeps its own
    assert [s["mutant"] for s in merged["survivors"]] == [
        "pkg.protocol.agents_helper.x_g__mutmut_1",
        "pkg.links.x_h__mutmut_4",
    ]
    assert merged["total"] == {"mutants": 20, "killed": 17, "equivalent": 1, "score": round(17 / 19, 4)}
    assert [(r["commit"], r["modules"]) for r in merged["runs"]] == [
        ("a1", ["pkg.protocol.agents_helper", "pkg.protocol.sim"]),
        ("b2", ["pkg.protocol.agent"]),
        ("c3", ["pkg.links"]),
    ]
