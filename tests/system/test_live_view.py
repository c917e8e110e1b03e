"""``swarm run --live``: a WebSocket client speaking the Foxglove protocol connects to a running
swarm and receives the advertised channels and messages (the scene and the step metrics)."""

from __future__ import annotations

import json
import struct
import threading
import time
from pathlib import Path
from typing import Any

import pytest
from websockets.exceptions import WebSocketException
from websockets.sync.client import connect

from swarm_runtime import exit_codes
from swarm_runtime.outputs.live_view import AGE_COLOURS, NO_AGGREGATE_COLOUR, link_colour
from swarm_runtime.run_config import RunMode
from swarm_runtime.supervise.launcher import LocalRun, free_port, run_local
from tests.system.conftest import run_config

SUBPROTOCOL = "foxglove.sdk.v1"  # what foxglove-sdk servers speak (the app offers it)
MESSAGE_DATA = 1


def watch(port: int, deadline: float) -> tuple[dict[str, Any], dict[str, list[bytes]]]:
    """Connect (retrying until the sim serves), subscribe to every channel, collect messages."""
    while True:
        try:
            socket = connect(f"ws://127.0.0.1:{port}", subprotocols=[SUBPROTOCOL], open_timeout=2)  # type: ignore[list-item]
            break
        except (OSError, WebSocketException):
            if time.monotonic() > deadline:
                raise
            time.sleep(0.1)
    channels: dict[int, dict[str, Any]] = {}
    received: dict[str, list[bytes]] = {}
    with socket:
        assert socket.subprotocol == SUBPROTOCOL
        while time.monotonic() < deadline:
            try:
                frame = socket.recv(timeout=max(0.05, deadline - time.monotonic()))
            except TimeoutError:
                break
            except WebSocketException:
                break  # the run ended and the server went
            if isinstance(frame, str):
                message = json.loads(frame)
                if message["op"] == "advertise":
                    new = [c for c in message["channels"] if c["id"] not in channels]
                    channels.update({c["id"]: c for c in new})
                    subscriptions = [{"id": c["id"], "channelId": c["id"]} for c in new]
                    socket.send(json.dumps({"op": "subscribe", "subscriptions": subscriptions}))
            elif frame[0] == MESSAGE_DATA:
                subscription, _stamp = struct.unpack_from("<IQ", frame, 1)
                received.setdefault(channels[subscription]["topic"], []).append(bytes(frame[13:]))
                if all(len(received.get(t, [])) >= 5 for t in ("/swarm/scene", "/swarm/metrics")):
                    break
    return {c["topic"]: c for c in channels.values()}, received


def test_a_foxglove_client_receives_the_scene_and_the_metrics_of_a_running_swarm(
    tmp_path: Path, model_file: Path
) -> None:
    port = free_port()
    # Realtime at 4 × T: 120 steps last about 5 s, time to connect and watch.
    config = run_config(model_file, 3, 120, "live", mode=RunMode.REALTIME, realtime_slowdown=4.0)
    outcome: dict[str, LocalRun] = {}
    runner = threading.Thread(
        target=lambda: outcome.update(run=run_local(config, tmp_path, progress=False, live_port=port))
    )
    runner.start()
    try:
        advertised, received = watch(port, deadline=time.monotonic() + 40.0)
    finally:
        runner.join(timeout=60)
    assert not runner.is_alive() and outcome["run"].exit_code == exit_codes.OK
    assert {"/swarm/scene", "/swarm/metrics"} <= set(advertised)
    assert advertised["/swarm/scene"]["schemaName"] == "foxglove.SceneUpdate"
    assert advertised["/swarm/metrics"]["encoding"] == "json"
    metrics = [json.loads(m) for m in received["/swarm/metrics"]]
    steps = [m["step"] for m in metrics]
    assert steps == sorted(steps) and len(set(steps)) == len(steps)
    assert {"flocking_error", "leader_target_distance"} <= set(metrics[-1]["task"])
    assert all(m["links"] >= 0 and m["actions_missed"] >= 0 for m in metrics)
    # every robot applied a command of a known age (realtime: held when its action came late)
    assert all(m["actions_zeroed"] >= 0 and m["median_action_age"] is not None for m in metrics[5:])
    assert len(received["/swarm/scene"]) >= 5 and all(len(m) > 50 for m in received["/swarm/scene"])


@pytest.mark.parametrize(
    ("ages", "expected"),
    [
        ((0, 0), AGE_COLOURS[0]),
        ((0, 2), AGE_COLOURS[2]),
        ((7, 1), AGE_COLOURS[-1]),
        ((-1, 0), NO_AGGREGATE_COLOUR),
    ],
)
def test_a_link_takes_the_colour_of_its_older_end_and_grey_without_an_aggregate(
    ages: tuple[int, int], expected: tuple[float, float, float]
) -> None:
    assert link_colour(*ages) == expected


def test_keep_serving_replays_the_finished_run_until_ctrl_c_and_exits_with_the_runs_code(
    tmp_path: Path, model_file: Path
) -> None:
    import signal
    import subprocess
    import sys

    import numpy as np

    port = free_port()
    out = tmp_path / "run"
    command = [sys.executable, "-m", "swarm_runtime.cli", "run", "--model", str(model_file),
               "--agents", "3", "--steps", "15", "--live", str(port), "--keep-serving", "--quiet",
               "--out", str(out)]  # fmt: skip
    proc = subprocess.Popen(command, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True)
    try:
        assert proc.stderr is not None
        deadline = time.monotonic() + 120.0
        lines = []
        while time.monotonic() < deadline:
            line = proc.stderr.readline()
            assert line or proc.poll() is None, "".join(lines)
            lines.append(line)
            if "its replay is served at" in line:
                break
        assert f"ws://127.0.0.1:{port}" in lines[-1], "".join(lines)
        assert proc.poll() is None  # still serving after the run
        advertised, received = watch(port, deadline=time.monotonic() + 30.0)
        assert {"/swarm/scene", "/swarm/metrics"} <= set(advertised)
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=30) == exit_codes.OK  # Ctrl-C ends the replay, not the run
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    # what it served is the run's own record, step by step
    with np.load(out / "trajectory.npz") as data:
        links = data["adjacency"][0].reshape(15, -1).astype(bool).sum(axis=1)
    metrics = [json.loads(m) for m in received["/swarm/metrics"]]
    assert metrics and all(m["links"] == links[m["step"]] for m in metrics)
    # from the start again at its end, at the run's pace
    from swarm_runtime.outputs.live_view import serve_finished_run
    from swarm_runtime.tasks import get_task

    paced: list[float] = []
    task = get_task("flocking")
    assert serve_finished_run(task, out, 0, task.time_step, sleep=paced.append, rounds=2) == 30
    assert paced == [task.time_step] * 30
