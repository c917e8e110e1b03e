"""``swarm run --live``: the running swarm served to the Foxglove app over its WebSocket protocol.

The simulation server publishes, once per step, through foxglove-sdk's server:

- ``/swarm/scene`` (``foxglove.SceneUpdate``, frame ``world``): the robots as spheres (the task's
  distinguished agent, the flocking leader, in red; a lost robot grey), the range graph's links
  coloured by the age of the aggregate each end combined from the other (green on time, yellow,
  orange, red for older; grey where an end combined no aggregate: dropped, or late past the
  oldest age used), and what the task's pictures add (the target, goals,
  obstacle outlines);
- ``/swarm/metrics`` (JSON): per step the task's :meth:`~swarm_runtime.tasks.base.Task.step_metrics`
  (the flocking error), the actions missed, the links without an aggregate, the median age.

Open the Foxglove app, "Open connection", ``ws://127.0.0.1:PORT``, add a 3D panel and a Plot
panel (docs/runtime.md, "Live view"). The server listens on loopback only. After the run,
:func:`serve_finished_run` serves its replay on the same port until Ctrl-C (``--keep-serving``),
for a client that connects late.
"""

from __future__ import annotations

import json
import signal
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from types import FrameType
from typing import Any

import numpy as np

from swarm_runtime.tasks.base import Task, WorldState

METRICS_SCHEMA: dict[str, Any] = {
    "type": "object",
    "title": "swarm_runtime.StepMetrics",
    "properties": {
        "step": {"type": "integer"},
        "time_s": {"type": "number"},
        "actions_missed": {"type": "integer"},
        "actions_zeroed": {"type": "integer", "description": "robots with no command to apply"},
        "median_action_age": {
            "type": ["number", "null"],
            "description": "steps since the applied commands were computed for (0: on time)",
        },
        "links": {"type": "integer", "description": "directed links of the range graph"},
        "links_without_aggregate": {"type": "integer"},
        "median_age": {"type": ["number", "null"]},
        "task": {"type": "object", "description": "the task's step metrics"},
    },
}

AGE_COLOURS = ((0.1, 0.7, 0.2), (0.95, 0.8, 0.1), (1.0, 0.5, 0.0), (0.85, 0.1, 0.1))
"""Link colour by aggregate age 0, 1, 2, ≥ 3 steps."""
NO_AGGREGATE_COLOUR = (0.55, 0.55, 0.55)


def link_colour(age_ij: int, age_ji: int) -> tuple[float, float, float]:
    """The colour of an undirected link from the ages each end used (−1: none): the older end
    decides, and a link an end heard nothing on is grey."""
    if age_ij < 0 or age_ji < 0:
        return NO_AGGREGATE_COLOUR
    return AGE_COLOURS[min(max(age_ij, age_ji), len(AGE_COLOURS) - 1)]


class LiveView:
    """A Foxglove WebSocket server on ``127.0.0.1:port``, fed one step at a time."""

    def __init__(self, task: Task[Any, Any], port: int) -> None:
        import foxglove
        from foxglove.channels import SceneUpdateChannel

        self.task = task
        self.context = foxglove.Context()
        self.server = foxglove.start_server(
            name="swarm_runtime", host="127.0.0.1", port=port, context=self.context
        )
        self.port = self.server.port
        self.scene = SceneUpdateChannel("/swarm/scene", context=self.context)
        self.metrics = foxglove.Channel(
            "/swarm/metrics", schema=METRICS_SCHEMA, message_encoding="json", context=self.context
        )

    def publish(
        self,
        step: int,
        state: WorldState,
        adjacency: np.ndarray,
        ages: np.ndarray,
        alive: np.ndarray,
        missing: np.ndarray,
        action_ages: np.ndarray | None = None,
    ) -> None:
        """One step of batch 1: ``adjacency`` (N, N), ``ages`` (N, N) receiver × sender, ``alive``,
        ``missing`` and ``action_ages`` (N,) (the age of the command each robot applies, −1: none)."""
        from foxglove.messages import (
            Color,
            LinePrimitive,
            LinePrimitiveLineType,
            Point3,
            Pose,
            SceneEntity,
            SceneUpdate,
            SpherePrimitive,
            Vector3,
        )

        stamp = int(time.time() * 1e9)
        positions = np.asarray(state.positions)[0]
        scene = self.task.scene(state, 0)

        def colour(rgb: tuple[float, float, float], a: float = 1.0) -> Any:
            return Color(r=rgb[0], g=rgb[1], b=rgb[2], a=a)

        def at(x: float, y: float) -> Any:
            return Pose(position=Vector3(x=x, y=y, z=0.0))

        spheres = []
        for i, (x, y) in enumerate(positions):
            rgb = (0.85, 0.15, 0.15) if i == scene.highlight else (0.15, 0.35, 0.85)
            if not alive[i]:
                rgb = NO_AGGREGATE_COLOUR
            spheres.append(
                SpherePrimitive(
                    pose=at(float(x), float(y)), size=Vector3(x=0.3, y=0.3, z=0.3), color=colour(rgb)
                )
            )
        points, colours = [], []
        n = len(positions)
        for i in range(n):
            for j in range(i + 1, n):
                if adjacency[i, j] > 0 or adjacency[j, i] > 0:
                    c = colour(link_colour(int(ages[i, j]), int(ages[j, i])), 0.8)
                    for k in (i, j):
                        points.append(Point3(x=float(positions[k, 0]), y=float(positions[k, 1]), z=0.0))
                        colours.append(c)
        line_list = LinePrimitiveLineType.LineList
        links = LinePrimitive(type=line_list, thickness=0.04, points=points, colors=colours)
        outlines = []
        for polygon in scene.polygons:
            loop = [Point3(x=float(px), y=float(py), z=0.0) for px, py in polygon]
            outlines.append(
                LinePrimitive(
                    type=LinePrimitiveLineType.LineLoop,
                    thickness=0.05,
                    points=loop,
                    color=colour((0.2, 0.2, 0.2)),
                )
            )
        marks = [
            SpherePrimitive(
                pose=at(p.xy[0], p.xy[1]), size=Vector3(x=0.2, y=0.2, z=0.2), color=colour((0.1, 0.6, 0.6))
            )
            for p in scene.points
        ]
        self.scene.log(
            SceneUpdate(
                entities=[
                    SceneEntity(frame_id="world", id="robots", spheres=spheres),
                    SceneEntity(frame_id="world", id="links", lines=[links]),
                    SceneEntity(frame_id="world", id="scene", lines=outlines, spheres=marks),
                ]
            ),
            log_time=stamp,
        )
        graph = adjacency > 0
        used = ages[graph]
        record = {
            "step": step,
            "time_s": step * self.task.time_step,
            "actions_missed": int(np.sum(missing)),
            **_action_metrics(action_ages, alive),
            "links": int(graph.sum()),
            "links_without_aggregate": int(np.sum(used < 0)),
            "median_age": float(np.median(used[used >= 0])) if np.any(used >= 0) else None,
            "task": self.task.step_metrics(state),
        }
        self.metrics.log(json.dumps(record), log_time=stamp)

    def close(self) -> None:
        self.server.stop()


def _action_metrics(action_ages: np.ndarray | None, alive: np.ndarray) -> dict[str, Any]:
    """How many live robots apply no command, and the median age of the commands applied."""
    if action_ages is None:
        return {"actions_zeroed": None, "median_action_age": None}
    live = np.asarray(action_ages)[np.asarray(alive, dtype=bool)]
    applied = live[live >= 0]
    return {
        "actions_zeroed": int(np.sum(live < 0)),
        "median_action_age": float(np.median(applied)) if applied.size else None,
    }


def serve_finished_run(
    task: Task[Any, Any],
    folder: Path,
    port: int,
    period_s: float,
    sleep: Callable[[float], None] = time.sleep,
    rounds: int | None = None,
    on_ready: Callable[[int], None] | None = None,
) -> int:
    """Serve a finished run's ``trajectory.npz`` to the Foxglove app on ``port``, step by step at
    ``period_s`` per step, from the start again when it ends, until Ctrl-C or SIGTERM (or for
    ``rounds`` passes); returns how many steps it served. ``on_ready`` is told the port it listens
    on (``port`` 0: any free one). What a client sees is what the run
    showed live: the states, graphs, aggregate ages, lost robots, missed actions and action ages
    the sim recorded."""
    with np.load(folder / "trajectory.npz") as data:
        arrays = {k: data[k] for k in data.files}
    fields = {k.removeprefix("state."): v for k, v in arrays.items() if k.startswith("state.")}
    steps = arrays["actions"].shape[1]
    view = LiveView(task, port)
    served = 0
    previous = None
    if threading.current_thread() is threading.main_thread():
        previous = signal.signal(signal.SIGTERM, _interrupt)  # SIGTERM ends it as Ctrl-C does
    try:
        if on_ready is not None:
            on_ready(view.port)
        done = 0
        while rounds is None or done < rounds:
            for t in range(steps):
                state = task.state_type.from_arrays({k: v[:, t] for k, v in fields.items()})
                view.publish(
                    t,
                    state,
                    arrays["adjacency"][0, t],
                    arrays["aggregate_age"][0, t],
                    arrays["alive"][0, t],
                    arrays["action_missing"][0, t],
                    arrays["action_age"][0, t] if "action_age" in arrays else None,
                )
                served += 1
                sleep(period_s)
            done += 1
    except KeyboardInterrupt:
        pass
    finally:
        view.close()
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
    return served


def _interrupt(signum: int, frame: FrameType | None) -> None:
    raise KeyboardInterrupt


def serve_run_folder(folder: Path, port: int) -> int:
    """:func:`serve_finished_run` for a run folder, at the run's own pace (its period, times the
    slowdown in realtime), saying where; returns the steps served."""
    from swarm_runtime.config import load_yaml_config
    from swarm_runtime.run_config import RunConfig, RunMode
    from swarm_runtime.tasks import task_with_overrides

    config = load_yaml_config(folder / "config.yaml", RunConfig)
    task = task_with_overrides(config.task, config.task_config)
    realtime = config.mode is RunMode.REALTIME
    period = config.wall_clock_period(task.time_step) if realtime else task.time_step

    def ready(actual: int) -> None:
        print(
            f"swarm run: the run is over; its replay is served at ws://127.0.0.1:{actual} "
            "(Foxglove: Open connection) until Ctrl-C",
            file=sys.stderr,
            flush=True,
        )

    return serve_finished_run(task, folder, port, period, on_ready=ready)
