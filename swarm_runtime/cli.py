"""The ``swarm`` command line: one entry point, one subcommand per job.

Heavy imports (torch, zenoh, matplotlib) happen inside the subcommand that
needs them, so ``swarm --help`` and the certify path start fast.

Exit codes: 0 success; 1 the job ran and failed (e.g. a run whose agent died,
a certificate asked to pass that does not); 2 bad input (usage, unreadable or
invalid file or config); 130 interrupted by Ctrl-C.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

EXIT_OK = 0
EXIT_FAILED = 1
EXIT_BAD_INPUT = 2
EXIT_INTERRUPTED = 130


class CliError(Exception):
    """A user-facing error: printed as one line, exit code 2."""


def _task_names() -> list[str]:
    return ["flocking"]


# ---------------------------------------------------------------- model / certify
def _cmd_model_init(args: argparse.Namespace) -> int:
    from swarm_runtime.model.weights import random_weights
    from swarm_runtime.tasks import get_task

    task = get_task(args.task)
    weights = random_weights(task.default_architecture(), seed=args.seed)
    weights.save(args.out)
    print(f"wrote untrained {args.task} model (seed {args.seed}) to {args.out}")
    return EXIT_OK


def _format_certificate_table(cert_summary: dict[str, object], support: str, s_bound_note: str) -> str:
    rows = [f"support: {support}  ({s_bound_note})", ""]
    header = f"{'layer':>5}  {'σ_q̂':>8}  {'σ_q̃':>8}  {'‖S̄_K‖∞':>9}  {'𝒜 (ISS)':>10}  {'𝒜_δ (δISS)':>11}"
    rows += [header, "-" * len(header)]
    layers = cert_summary["layers"]
    assert isinstance(layers, list)
    for layer in layers:
        rows.append(
            f"{layer['layer']:>5}  {layer['sigma_q_hat']:>8.4f}  {layer['sigma_q_tilde']:>8.4f}  "
            f"{layer['S_norm']:>9.3f}  {layer['iss']:>10.4f}  {layer['diss']:>11.4f}"
        )
    rows.append("")
    rows.append(f"ISS  (Theorems 1, 3: every 𝒜 < 1):   {'yes' if cert_summary['iss'] else 'no'}")
    rows.append(f"δISS (Theorems 2, 4: every 𝒜_δ < 1): {'yes' if cert_summary['diss'] else 'no'}")
    return "\n".join(rows)


def _cmd_certify(args: argparse.Namespace) -> int:
    from swarm_runtime.model.weights import ModelFileError, load_weights
    from swarm_runtime.stability.certificate import certify

    try:
        weights = load_weights(args.model)
        cert = certify(weights, support=args.support, max_degree=args.max_degree)
    except ModelFileError as exc:
        raise CliError(str(exc)) from exc
    except ValueError as exc:
        raise CliError(f"{args.model}: {exc}") from exc
    summary = cert.summary()
    if args.json:
        print(json.dumps(summary))
    else:
        note = (
            "no degree assumption needed"
            if cert.max_degree is None
            else f"assumes every node has at most {cert.max_degree} neighbours"
        )
        print(_format_certificate_table(summary, cert.support.value, note))
    if (args.require == "iss" and not cert.iss) or (args.require == "diss" and not cert.diss):
        return EXIT_FAILED
    return EXIT_OK


# ---------------------------------------------------------------- demo
def _cmd_demo(args: argparse.Namespace) -> int:
    from swarm_runtime.demo import run_demo

    return run_demo(out=Path(args.out), json_output=args.json)


# ---------------------------------------------------------------- parser
def build_parser() -> argparse.ArgumentParser:
    """The full ``swarm`` argument parser (also used to document the CLI)."""
    parser = argparse.ArgumentParser(
        prog="swarm",
        description="Gated GNN swarm controllers: train, certify (ISS/δISS), evaluate and run over Zenoh.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    model = sub.add_parser("model", help="create model files", description="Create GGNN model files.")
    model_sub = model.add_subparsers(dest="model_command", metavar="ACTION", required=True)
    init = model_sub.add_parser(
        "init",
        help="write an untrained model with a task's default architecture",
        description="Write an untrained model (safetensors) with the task's default architecture.",
    )
    init.add_argument("--task", required=True, choices=_task_names(), help="task whose architecture to use")
    init.add_argument("--seed", type=int, default=0, help="random seed of the initial weights (default 0)")
    init.add_argument("--out", required=True, type=Path, help="output .safetensors file")
    init.set_defaults(handler=_cmd_model_init)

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
        "--require",
        choices=["iss", "diss"],
        default=None,
        help="exit 1 unless the model is certified ISS / δISS",
    )
    cert.set_defaults(handler=_cmd_certify)

    demo = sub.add_parser(
        "demo", help="run the shipped demo", description="Run the shipped demo on its embedded defaults."
    )
    demo.add_argument("--out", default="runs/demo", help="output folder (default runs/demo)")
    demo.add_argument("--json", action="store_true", help="print the results as JSON")
    demo.set_defaults(handler=_cmd_demo)

    for register in _EXTRA_COMMANDS:
        register(sub)
    return parser


_EXTRA_COMMANDS: list[Callable[[argparse._SubParsersAction[argparse.ArgumentParser]], None]] = []


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``swarm``; returns the process exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        code: int = args.handler(args)
    except CliError as exc:
        print(f"swarm {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print(f"swarm {args.command}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    return code


if __name__ == "__main__":
    sys.exit(main())
