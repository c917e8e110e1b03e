"""The link options ``run``, ``demo`` and ``sweep`` share, and the impairment config they build."""

from __future__ import annotations

import argparse

from swarm_runtime.cli.common import (
    CliError,
    default_of,
    validation_line,
)


def outage_window(text: str) -> tuple[int, int, int]:
    """'ROBOT:START:STEPS' → (robot, start step, steps)."""
    try:
        robot, start, steps = (int(part) for part in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"not ROBOT:START:STEPS: {text!r} (e.g. 3:100:50)") from None
    return robot, start, steps


def add_link_arguments(parser: argparse.ArgumentParser) -> None:
    """Loss and delay-use options beyond latency/jitter/drop (``run``, ``demo``, ``sweep``)."""
    from swarm_runtime.comm.impairment import ImpairmentConfig, Outages
    from swarm_runtime.run_config import RunConfig

    group = parser.add_argument_group("links (docs/runtime.md, 'Delays and loss')")
    group.add_argument(
        "--drop-per-metre",
        type=float,
        default=default_of(ImpairmentConfig, "drop_per_metre"),
        help="extra drop probability per metre of link",
    )
    group.add_argument(
        "--burst",
        type=float,
        nargs="+",
        metavar="P",
        default=None,
        help="bursty loss, a Gilbert-Elliott channel per link: ENTER_BAD LEAVE_BAD [LOSS_BAD [LOSS_GOOD]] "
        "(per-step probabilities; e.g. 0.05 0.3: bursts of ~3 steps, 14 %% of the time)",
    )
    group.add_argument(
        "--reception",
        type=float,
        nargs="+",
        metavar="M",
        default=None,
        help="logistic loss over link length: HALF_RANGE_M [WIDTH_M] (half the messages lost at "
        "HALF_RANGE_M metres; width default 0.5)",
    )
    group.add_argument(
        "--outage",
        type=outage_window,
        action="append",
        default=[],
        metavar="ROBOT:START:STEPS",
        help="robot's radio off for STEPS steps from step START, every link both ways (repeatable)",
    )
    group.add_argument(
        "--outage-rate",
        type=float,
        default=default_of(Outages, "rate"),
        help="random outages: probability per robot and step that a working radio fails",
    )
    group.add_argument(
        "--outage-mean-steps",
        type=float,
        default=default_of(Outages, "mean_steps"),
        help="mean length of a random outage [steps]",
    )
    group.add_argument(
        "--max-age-steps",
        type=int,
        default=default_of(RunConfig, "max_age_steps"),
        help="oldest aggregate (steps past its own) an agent still combines; 0: a late or lost one is a "
        "link down",
    )


def impairment_from_args(args: argparse.Namespace, latency: float, jitter: float, drop: float, seed: int):  # type: ignore[no-untyped-def]
    """The :class:`ImpairmentConfig` of the link options; raises CliError with the field and reason."""
    from pydantic import ValidationError

    from swarm_runtime.comm.impairment import (
        BurstLoss,
        ImpairmentConfig,
        Outages,
        OutageWindow,
        ReceptionCurve,
    )

    try:
        burst = None
        if args.burst is not None:
            if not 2 <= len(args.burst) <= 4:
                raise CliError("--burst takes ENTER_BAD LEAVE_BAD [LOSS_BAD [LOSS_GOOD]]")
            names = ["enter_bad", "leave_bad", "loss_bad", "loss_good"]
            burst = BurstLoss(**dict(zip(names, args.burst, strict=False)))
        reception = None
        if args.reception is not None:
            if not 1 <= len(args.reception) <= 2:
                raise CliError("--reception takes HALF_RANGE_M [WIDTH_M]")
            reception = ReceptionCurve(**dict(zip(["half_range_m", "width_m"], args.reception, strict=False)))
        windows = [OutageWindow(robot=r, start_step=a, steps=n) for r, a, n in args.outage]
        return ImpairmentConfig(
            latency_ms=latency,
            jitter_ms=jitter,
            drop=drop,
            drop_per_metre=args.drop_per_metre,
            burst=burst,
            reception=reception,
            outages=Outages(windows=windows, rate=args.outage_rate, mean_steps=args.outage_mean_steps),
            seed=seed,
        )
    except ValidationError as exc:
        raise CliError(validation_line(exc)) from None
