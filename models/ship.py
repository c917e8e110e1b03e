"""Ship the campaign's models: copy every finished main arm of ``models/campaign.py`` into ``models/``.

    python models/ship.py [--root runs/campaign] [--table]

Seed 0 of arm ``A`` becomes ``models/A.safetensors``, seeds 1 and 2 ``models/A_seed{1,2}.safetensors``
(the tight arms as ``*_tight_sggnn``, see ARMS);
each with a folder of the same stem holding its ``certificate.json``, ``config.yaml``,
``history.json`` and ``training_curves.png``. The flocking sGGNN of seed 0 is also the package's
demo model (``swarm_runtime/assets/``). Sensitivity and scaling arms stay in the campaign folder.
``--table`` prints models/README.md's table from the shipped files instead of copying.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from swarm_runtime.model.weights import load_weights  # noqa: E402 - after the path fix
from swarm_runtime.stability.certificate import certify  # noqa: E402

ARMS = {
    "flocking_ggnn": "flocking_ggnn",
    "flocking_sggnn": "flocking_sggnn",
    "flocking_sggnn_tight": "flocking_tight_sggnn",
    "flocking_laplacian_ggnn": "flocking_laplacian_ggnn",
    "flocking_laplacian_sggnn": "flocking_laplacian_sggnn",
    "flocking_laplacian_sggnn_tight": "flocking_laplacian_tight_sggnn",
    "motion_ggnn": "motion_ggnn",
    "motion_sggnn": "motion_sggnn",
    "motion_sggnn_tight": "motion_tight_sggnn",
}
"""Campaign arm → shipped name. The tight arms are ``*_tight_sggnn`` so that a seed glob such as
``models/flocking_sggnn*.safetensors`` names one arm only."""
SEEDS = (0, 1, 2)
FOLDER_FILES = ("certificate.json", "config.yaml", "history.json", "training_curves.png")
DEMO = ROOT / "swarm_runtime" / "assets" / "flocking_sggnn.safetensors"


def shipped_stem(arm: str, seed: int) -> str:
    name = ARMS[arm]
    return name if seed == 0 else f"{name}_seed{seed}"


def ship(root: Path) -> list[str]:
    """Copy every arm and seed; refuses (nothing copied) when one of them is not finished."""
    jobs = [f"{arm}_seed{seed}" for arm in ARMS for seed in SEEDS]
    missing = [job for job in jobs if not (root / job / "model.safetensors").exists()]
    if missing:
        raise SystemExit(f"not finished in {root}: {', '.join(missing)}")
    copied = []
    for arm in ARMS:
        for seed in SEEDS:
            job, stem = root / f"{arm}_seed{seed}", shipped_stem(arm, seed)
            shutil.copyfile(job / "model.safetensors", ROOT / "models" / f"{stem}.safetensors")
            folder = ROOT / "models" / stem
            folder.mkdir(exist_ok=True)
            for name in FOLDER_FILES:
                shutil.copyfile(job / name, folder / name)
            copied.append(stem)
    shutil.copyfile(ROOT / "models" / "flocking_sggnn.safetensors", DEMO)
    return copied


def training_seconds(stem: str) -> float:
    """The training's own time from its history (epochs, DAgger rounds, closed-loop selection):
    unlike the campaign's wall clock, it survives the stops and resumes of a long job."""
    history = json.loads((ROOT / "models" / stem / "history.json").read_text())
    keys = ("seconds", "dagger_seconds", "closed_loop_seconds")
    return sum(float(epoch.get(key) or 0.0) for epoch in history for key in keys)


def table() -> str:
    """models/README.md's table: one row per shipped file, from its metadata and history."""
    header = ("file", "seed", "𝒜_δ standard / tight", "δISS", "exported epoch", "validation MSE", "training")
    rows = ["| " + " | ".join(header) + " |", "|---" * len(header) + "|"]
    for arm in ARMS:
        for seed in SEEDS:
            stem = shipped_stem(arm, seed)
            weights = load_weights(ROOT / "models" / f"{stem}.safetensors")
            cert = certify(weights)
            training = weights.training
            standard, tight = max(cert.diss_values), max(cert.diss_tight_values)
            verdict = {"standard": "yes", "tight": "yes, by the tight bound"}.get(str(cert.diss_bound), "no")
            seconds = training_seconds(stem)
            loss = weights.validation_loss
            rows.append(
                f"| `{stem}.safetensors` | {seed} | {standard:.4g} / {tight:.3g} | {verdict} | "
                f"{training.get('selected_epoch', '–')} of {training.get('epochs', '–')} | "
                f"{'–' if loss is None else f'{loss:.4g}'} | "
                f"{seconds / 60:.0f} min |"
            )
    return "\n".join(rows)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0], allow_abbrev=False)
    parser.add_argument("--root", type=Path, default=ROOT / "runs" / "campaign", help="the campaign's folder")
    parser.add_argument("--table", action="store_true", help="print models/README.md's table, copy nothing")
    args = parser.parse_args()
    if args.table:
        print(table())
        return 0
    copied = ship(args.root.resolve())
    print(f"shipped {len(copied)} models into models/ and the demo model into {DEMO.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
