"""``swarm certify``: the ISS/δISS certificate of a model file, optionally measured on a task."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from swarm_runtime import exit_codes
from swarm_runtime.cli.common import CliError
from swarm_runtime.cli.parsing import default_task, task_names
from swarm_runtime.cli.render import format_certificate_table, format_measured


def register(sub: Any) -> None:
    """Add this command's parser to ``swarm``'s subcommands."""
    cert = sub.add_parser(
        "certify",
        help="print the ISS/δISS certificate of a model",
        description="Compute the paper's ISS (Thm. 1, 3) and δISS (Thm. 2, 4) conditions from the weights.",
    )
    cert.add_argument("model", type=Path, help="model file (.safetensors)")
    cert.add_argument("--json", action="store_true", help="print JSON instead of a table")
    cert.add_argument(
        "--support",
        default=None,
        choices=["laplacian", "random_walk_laplacian", "normalized_laplacian", "adjacency"],
        help="certify for another support kind than the model's own",
    )
    cert.add_argument("--max-degree", type=int, default=None, help="maximum node degree the bound may assume")
    cert.add_argument(
        "--paper",
        action="store_true",
        help="also print Theorems 1-2 exactly as the paper prints them (not a bound; for comparison)",
    )
    cert.add_argument(
        "--measure",
        action="store_true",
        help="also measure the contraction and memory of the state on expert trajectories of --task",
    )
    cert.add_argument("--task", choices=task_names(), default=default_task(), help="task for --measure")
    cert.add_argument(
        "--measure-trajectories", type=int, default=20, help="expert trajectories for --measure"
    )
    cert.add_argument("--measure-seed", type=int, default=1, help="seed of those trajectories")
    cert.add_argument(
        "--require",
        choices=["iss", "diss"],
        default=None,
        help="exit 1 unless the model is certified ISS / δISS",
    )
    cert.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    """Print the certificate (and measurements); exit 1 if ``--require`` is not met."""
    from swarm_runtime.model.weights import ModelFileError, load_weights
    from swarm_runtime.stability.certificate import certify, printed_certificate

    try:
        weights = load_weights(args.model)
        cert = certify(weights, support=args.support, max_degree=args.max_degree)
    except ModelFileError as exc:
        raise CliError(str(exc)) from exc
    except ValueError as exc:
        raise CliError(f"{args.model}: {exc}") from exc
    summary = cert.summary()
    if args.paper:
        summary["paper_printed"] = [
            layer.model_dump() for layer in printed_certificate(weights, args.support, args.max_degree)
        ]
    measured = None
    if args.measure:
        measured = _measure(weights, args)
        summary = {**summary, "measured": measured}
    if args.json:
        print(json.dumps(summary))
    else:
        note = (
            "no degree assumption needed"
            if cert.max_degree is None
            else f"assumes every node has at most {cert.max_degree} neighbours"
        )
        print(format_certificate_table(summary, cert.support.value, note))
        if measured is not None:
            print(format_measured(measured))
    if (args.require == "iss" and not cert.iss) or (args.require == "diss" and not cert.diss):
        return exit_codes.FAILED
    return exit_codes.OK


def _measure(weights: object, args: argparse.Namespace) -> dict[str, object]:
    from swarm_runtime.evaluation.dynamics import measure_dynamics
    from swarm_runtime.model.weights import ModelWeights
    from swarm_runtime.tasks import get_task
    from swarm_runtime.train.dataset import DatasetConfig, generate_expert_dataset

    assert isinstance(weights, ModelWeights)
    task = get_task(args.task)
    data = generate_expert_dataset(
        task,
        DatasetConfig(
            **{
                **task.dataset_defaults,
                "trajectories": args.measure_trajectories,
                "split": (0.0, 0.0, 1.0),
                "seed": args.measure_seed,
            }
        ),
    )
    return measure_dynamics(weights, task, data.groups)
