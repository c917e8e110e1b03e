"""Helpers for tests that start real processes: every one started is ended, also on failure."""

from __future__ import annotations

import json
import os
import signal
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

from swarm_runtime.cli import main as swarm_main
from swarm_runtime.comm.impairment import ImpairmentConfig
from swarm_runtime.config import dump_yaml_config
from swarm_runtime.run_config import RunConfig, RunMode
from swarm_runtime.supervise.launcher import ProcessGroup, free_port, start_router

ROOT = Path(__file__).resolve().parents[2]

# These tests send SIGINT as a terminal's Ctrl-C would. A shell without job control starts
# background jobs with SIGINT ignored, and an ignored signal stays ignored in every child, so a
# suite started that way would test a process that cannot be interrupted. A handled signal is
# reset to the default on exec, which Python turns into KeyboardInterrupt again.
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)


@pytest.fixture(scope="session")
def model_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An untrained model with the real flocking architecture."""
    path = tmp_path_factory.mktemp("model") / "flocking.safetensors"
    assert swarm_main(["model", "init", "--task", "flocking", "--seed", "7", "--out", str(path)]) == 0
    return path


def same_evaluation(a: Path, b: Path) -> None:
    """Two evaluation folders hold the same study: results.csv byte for byte, summary.json but for
    the folder's own path and the command (each names its own flags: workers, collector, out)."""
    assert (a / "results.csv").read_text() == (b / "results.csv").read_text()

    def summary(folder: Path) -> dict[str, object]:
        document = json.loads((folder / "summary.json").read_text().replace(str(folder), "OUT"))
        assert document.pop("command").startswith("swarm eval ")
        return document  # type: ignore[no-any-return]

    assert summary(a) == summary(b)


def run_config(model: Path, agents: int, steps: int, run_id: str, **changes: object) -> RunConfig:
    base: dict[str, object] = {
        "run_id": run_id,
        "task": "flocking",
        "agents": agents,
        "model": str(model),
        "mode": RunMode.LOCKSTEP,
        "steps": steps,
        "seed": 3,
        "ready_timeout_s": 60.0,
        "stop_grace_s": 3.0,
        # a dead sim ends the agents after this grace: short here, where no partition is meant
        "sim_loss_grace_s": 1.0,
        "impairment": ImpairmentConfig(),
        # drawing is a CPU second per run; the tests that look at the plots ask for them
        "plot": False,
    }
    return RunConfig(**{**base, **changes})  # type: ignore[arg-type]


class Swarm:
    """Router + sim + agents started by hand (for tests that kill one of them)."""

    def __init__(self, config: RunConfig, folder: Path) -> None:
        self.config = config
        self.folder = folder
        self.group = ProcessGroup()
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.config_path = folder / "run.yaml"
        folder.mkdir(parents=True, exist_ok=True)
        self.config_path.write_text(dump_yaml_config(config))
        # unkeyed (no SWARM_KEY): these swarms test the rules that hold without message keys
        self.env = {**{k: v for k, v in os.environ.items() if k != "SWARM_KEY"}, "PYTHONPATH": str(ROOT)}
        self.router = start_router(self.group, self.endpoint, env=self.env)
        self.sim = None
        self.agents: dict[int, object] = {}

    def start_sim(self) -> None:
        self.sim = self.group.start(
            "sim",
            [
                sys.executable,
                "-m",
                "sim_server",
                "--config",
                str(self.config_path),
                "--out",
                str(self.folder),
                "--connect",
                self.endpoint,
            ],
            log_path=self.folder / "sim.log",
            env=self.env,
        )

    def start_agent(self, i: int) -> None:
        self.agents[i] = self.group.start(
            f"agent {i}",
            [
                sys.executable,
                "-m",
                "agent",
                "--config",
                str(self.config_path),
                "--id",
                str(i),
                "--connect",
                self.endpoint,
            ],
            log_path=self.folder / f"agent_{i}.log",
            env=self.env,
        )

    def kill_agent(self, i: int) -> None:
        """SIGKILL agent ``i`` and reap it, as a crash would."""
        victim = self.agents[i].process
        os.kill(victim.pid, signal.SIGKILL)
        victim.wait(timeout=10)

    def start_all(self) -> None:
        """The simulation server and every agent of the config."""
        self.start_sim()
        for i in range(self.config.agents):
            self.start_agent(i)

    @contextmanager
    def watching(self) -> Iterator[StepWatcher]:
        """A :class:`StepWatcher` on a Zenoh session of the test's own, both closed on exit."""
        from swarm_runtime.comm.keys import RunKeys
        from swarm_runtime.comm.session import ZenohOptions, open_session

        with open_session(ZenohOptions(connect=(self.endpoint,))) as session:
            watcher = StepWatcher(session, RunKeys(self.config.run_id))
            try:
                yield watcher
            finally:
                watcher.subscriber.undeclare()

    def close(self) -> None:
        self.group.shutdown(grace=2.0, last=[self.router])
        assert not self.group.alive(), "a child survived shutdown"


@pytest.fixture
def swarm_factory(tmp_path: Path) -> Iterator[object]:
    """Build :class:`Swarm` objects; all their processes are ended at teardown."""
    made: list[Swarm] = []

    def make(config: RunConfig) -> Swarm:
        swarm = Swarm(config, tmp_path / f"swarm{len(made)}")
        made.append(swarm)
        return swarm

    yield make
    for swarm in made:
        swarm.close()


class StepWatcher:
    """Counts the observations the sim sends, from a Zenoh session of the test's own."""

    def __init__(self, session: object, keys: object) -> None:
        self.latest = -1
        self.changed = threading.Condition()
        from swarm_runtime.comm.auth import TAG_BYTES
        from swarm_runtime.comm.messages import ObservationMsg, decode

        def on_obs(sample: object) -> None:
            payload = sample.payload.to_bytes()  # type: ignore[attr-defined]
            try:
                step = decode(payload, ObservationMsg).step
            except Exception:
                try:  # a keyed run's observation: its tag follows (a watcher reads, it cannot check)
                    step = decode(payload[:-TAG_BYTES], ObservationMsg).step
                except Exception:
                    return
            with self.changed:
                self.latest = max(self.latest, step)
                self.changed.notify_all()

        self.subscriber = session.declare_subscriber(f"{keys.prefix}/data/obs/*", on_obs)  # type: ignore[attr-defined]

    def wait_for(self, step: int, timeout: float) -> int:
        deadline = time.monotonic() + timeout
        with self.changed:
            while self.latest < step:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise TimeoutError(f"the run did not reach step {step} in {timeout} s (at {self.latest})")
                self.changed.wait(remaining)
            return self.latest


def descendants(pid: int) -> set[int]:
    """Every live process below ``pid`` (children in their own sessions included), from /proc."""
    parents: dict[int, int] = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
        except OSError:
            continue
        # the command name may hold spaces and parentheses: the fields start after the last ')'
        fields = stat.rsplit(")", 1)[1].split()
        if fields[0] != "Z":
            parents[int(entry.name)] = int(fields[1])
    found: set[int] = set()
    frontier = [pid]
    while frontier:
        parent = frontier.pop()
        children = [child for child, ppid in parents.items() if ppid == parent and child not in found]
        found.update(children)
        frontier += children
    return found


def still_running(pids: set[int]) -> set[int]:
    """Those of ``pids`` that exist and are not zombies."""
    alive = set()
    for pid in pids:
        try:
            state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
        except OSError:
            continue
        if state != "Z":
            alive.add(pid)
    return alive


def outliving(pids: set[int], within: float) -> set[int]:
    """Those of ``pids`` still running after ``within`` seconds; they are killed, so a failing
    test leaves nothing behind either."""
    deadline = time.monotonic() + within
    while still_running(pids) and time.monotonic() < deadline:
        time.sleep(0.1)
    left = still_running(pids)
    for pid in left:
        os.kill(pid, signal.SIGKILL)
    return left
