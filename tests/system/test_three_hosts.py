"""Three hosts emulated by network namespaces, each with its ``swarm host`` daemon, and one
``swarm run --hosts`` on host a: the run equals the centralized model to 1e-9 in lockstep; a host
killed mid-run is named with exit 10 and nothing of the run is left in any namespace; a host
whose daemon holds another key is refused and named.

Host a (the launcher, its router and the sim) is joined to b and to c by a veth pair each (a star,
as a hub with two remote hosts). Every namespace is removed at the end, also on failure, and none
may hold a process then. Needs root (``ip netns``); skipped with the reason elsewhere.
"""

from __future__ import annotations

import os
import secrets
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from swarm_runtime import exit_codes
from swarm_runtime.comm.auth import Key, host_key, write_key_file
from swarm_runtime.config import load_yaml_config
from swarm_runtime.run_config import RunConfig
from tests.system.conftest import ROOT
from tests.system.test_runtime import centralized_delayed_rollout

PORT = 7447  # inside the test's own namespaces: nothing else listens there
SIDES = ("a", "b", "c")
AGENTS = {"a": [0, 1], "b": [2, 3], "c": [4, 5]}


def _ip(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=10)


@dataclass
class Star:
    """Namespaces a, b, c; b and c each reach a at ``hub[side]``."""

    folder: Path
    ns: dict[str, str]
    hub: dict[str, str]
    launcher: Key = field(default_factory=Key.generate)
    daemons: dict[str, subprocess.Popen[bytes]] = field(default_factory=dict)

    def pids(self, side: str) -> set[int]:
        return {int(p) for p in _ip("netns", "pids", self.ns[side]).stdout.split()}

    def start_daemon(self, side: str, key: Key | None = None) -> None:
        key_file = self.folder / f"{side}.key"
        write_key_file(key_file, key or host_key(self.launcher, side))
        log = (self.folder / f"host_{side}.log").open("ab")
        self.daemons[side] = subprocess.Popen(
            ["ip", "netns", "exec", self.ns[side], sys.executable, "-m", "swarm_runtime.cli", "host",
             "--name", side, "--connect", f"tcp/{self.hub[side]}:{PORT}", "--key-file", str(key_file),
             "--workdir", str(self.folder / f"work_{side}")],
            stdout=log, stderr=log, start_new_session=True, env={**os.environ, "PYTHONPATH": str(ROOT)},
        )  # fmt: skip

    def stop_daemon(self, side: str, sig: signal.Signals = signal.SIGTERM) -> None:
        daemon = self.daemons[side]
        if daemon.poll() is None:
            os.killpg(daemon.pid, sig)
            try:
                daemon.wait(timeout=30)
            except subprocess.TimeoutExpired:
                os.killpg(daemon.pid, signal.SIGKILL)
                daemon.wait()

    def run(self, model: Path, steps: int, timeout_s: str = "60") -> list[str]:
        write_key_file(self.folder / "launcher.key", self.launcher)
        return ["ip", "netns", "exec", self.ns["a"], sys.executable, "-m", "swarm_runtime.cli", "run",
                "--hosts", str(self.folder / "hosts.yaml"), "--listen", f"tcp/0.0.0.0:{PORT}",
                "--launcher-key", str(self.folder / "launcher.key"), "--model", str(model),
                "--agents", "6", "--seed", "4", "--steps", str(steps), "--hosts-timeout", timeout_s,
                "--out", str(self.folder / "out")]  # fmt: skip


@pytest.fixture
def star(tmp_path: Path) -> Iterator[Star]:
    if sys.platform != "linux" or os.geteuid() != 0 or shutil.which("ip") is None:
        pytest.skip("emulating three hosts needs Linux, root and iproute2's ip (ip netns)")
    tag = secrets.token_hex(3)
    ns = {side: f"swarm3-{side}-{tag}" for side in SIDES}
    subnet = {side: f"10.214.{secrets.randbelow(120) * 2 + k}" for k, side in enumerate(("b", "c"))}
    created: list[str] = []
    try:
        for side in SIDES:
            made = _ip("netns", "add", ns[side])
            if made.returncode != 0:
                pytest.skip(f"cannot create a network namespace here: {made.stderr.strip()}")
            created.append(ns[side])
        commands = [["-n", ns[s], "link", "set", "lo", "up"] for s in SIDES]
        for side in ("b", "c"):
            near, far = f"s3a{side}{tag}", f"s3{side}{tag}"
            commands += [
                [
                    "link",
                    "add",
                    near,
                    "netns",
                    ns["a"],
                    "type",
                    "veth",
                    "peer",
                    "name",
                    far,
                    "netns",
                    ns[side],
                ],
                ["-n", ns["a"], "addr", "add", f"{subnet[side]}.1/24", "dev", near],
                ["-n", ns[side], "addr", "add", f"{subnet[side]}.2/24", "dev", far],
                ["-n", ns["a"], "link", "set", near, "up"],
                ["-n", ns[side], "link", "set", far, "up"],
            ]
        for command in commands:
            done = _ip(*command)
            assert done.returncode == 0, f"ip {' '.join(command)}: {done.stderr}"
        hub = {"a": "127.0.0.1", "b": f"{subnet['b']}.1", "c": f"{subnet['c']}.1"}
        (tmp_path / "hosts.yaml").write_text(
            "run_id: three-hosts\nagents: 6\nhosts:\n"
            + "".join(
                f"  - {{name: {s}, address: {hub[s]}, sim: {str(s == 'a').lower()}, agents: {AGENTS[s]}}}\n"
                for s in SIDES
            )
        )
        star = Star(tmp_path, ns, hub)
        try:
            for side in SIDES:
                star.start_daemon(side)
            yield star
        finally:
            for side in SIDES:
                if side in star.daemons:
                    star.stop_daemon(side)
    finally:
        for name in created:
            deadline = time.monotonic() + 20
            while (left := _ip("netns", "pids", name).stdout.split()) and time.monotonic() < deadline:
                time.sleep(0.2)
            for pid in left:
                os.kill(int(pid), signal.SIGKILL)
            _ip("netns", "del", name)
            assert not left, f"processes left in {name}: {left}"


def test_a_run_over_three_hosts_from_one_command_equals_the_centralized_model(
    star: Star, model_file: Path
) -> None:
    done = subprocess.run(star.run(model_file, 60), capture_output=True, text=True, timeout=300)
    assert done.returncode == exit_codes.OK, done.stderr[-3000:]
    for side in ("b", "c"):
        assert f"[{side}] agent {AGENTS[side][-1]} exited 0" in done.stderr
    config = load_yaml_config(star.folder / "out" / "config.yaml", RunConfig)
    reference = centralized_delayed_rollout(config, model_file)
    with np.load(star.folder / "out" / "trajectory.npz") as data:
        np.testing.assert_allclose(data["actions"], reference.actions, rtol=0, atol=1e-9)
        np.testing.assert_allclose(data["state.positions"], reference.states.positions, rtol=0, atol=1e-9)
    deadline = time.monotonic() + 30  # each daemon reaps its launch; only the daemon stays
    while any(star.pids(s) != {star.daemons[s].pid} for s in SIDES) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert all(star.pids(s) == {star.daemons[s].pid} for s in SIDES)


@pytest.mark.slow  # CI time: the loopback case runs by default (test_hosts)
def test_a_host_killed_mid_run_is_named_and_nothing_of_the_run_is_left_anywhere(
    star: Star, model_file: Path
) -> None:
    run = subprocess.Popen(star.run(model_file, 100_000), stderr=subprocess.PIPE, text=True)
    assert run.stderr is not None
    lines: list[str] = []
    try:
        deadline = time.monotonic() + 180
        while not any("[c] agent 5: READY" in line for line in lines):
            assert time.monotonic() < deadline and run.poll() is None, "".join(lines)
            lines.append(run.stderr.readline())
        star.stop_daemon("c", signal.SIGKILL)  # host c goes, its agents with it
        assert run.wait(timeout=120) == exit_codes.HOST_LOST, "".join(lines)
        assert "host c was lost" in run.stderr.read()
    finally:
        if run.poll() is None:
            run.kill()
            run.wait()
    deadline = time.monotonic() + 30
    while any(star.pids(s) - {star.daemons[s].pid} for s in SIDES) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert star.pids("c") == set(), "host c's agents outlived it"
    assert star.pids("a") == {star.daemons["a"].pid} and star.pids("b") == {star.daemons["b"].pid}


@pytest.mark.slow  # CI time: the loopback case runs by default (test_hosts)
def test_a_host_whose_daemon_holds_another_key_is_refused_and_named(star: Star, model_file: Path) -> None:
    star.stop_daemon("b")
    star.start_daemon("b", Key.generate())  # not derived from the launcher's key
    done = subprocess.run(
        star.run(model_file, 30, timeout_s="8"), capture_output=True, text=True, timeout=300
    )
    assert done.returncode == exit_codes.NOT_READY, done.stderr[-3000:]
    assert "host b did not answer with its key within 8 s" in done.stderr
    deadline = time.monotonic() + 30
    while any(star.pids(s) - {star.daemons[s].pid} for s in SIDES) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert all(star.pids(s) == {star.daemons[s].pid} for s in SIDES), "a host kept a process of the run"
