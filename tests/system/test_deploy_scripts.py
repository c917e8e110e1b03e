"""The deploy scripts and the commands they rely on: they refuse what would fail silently, wait
for their router, and end when their processes do."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

from swarm_runtime import exit_codes
from swarm_runtime.config import dump_yaml_config
from swarm_runtime.deploy.plan import HostMap, write_plan
from swarm_runtime.supervise.launcher import free_port
from tests.system.conftest import ROOT, outliving, run_config
from tests.system.test_runtime import _processes_mentioning

BIN = str(Path(sys.executable).parent)
ENV = {**os.environ, "PATH": f"{BIN}:{os.environ['PATH']}", "PYTHONPATH": str(ROOT)}


def planned(tmp_path: Path, model_file: Path, run_id: str) -> tuple[Path, Path]:
    hosts = HostMap.model_validate(
        {
            "run_id": "planned",
            "agents": 2,
            "hosts": [
                {"name": "a", "address": "127.0.0.1", "port": free_port(), "sim": True, "agents": [0, 1]}
            ],
        }
    )
    write_plan(hosts, tmp_path / "plan")
    run_yaml = tmp_path / "run.yaml"
    run_yaml.write_text(dump_yaml_config(run_config(model_file, agents=2, steps=20, run_id=run_id)))
    return tmp_path / "plan" / "a", run_yaml


def test_a_run_config_of_another_run_id_is_refused_before_anything_starts(
    tmp_path: Path, model_file: Path
) -> None:
    host, run_yaml = planned(tmp_path, model_file, run_id="another")
    script = ROOT / "deploy" / "launch_planned_host.sh"
    done = subprocess.run(
        ["bash", str(script), str(host), str(run_yaml)], capture_output=True, text=True, env=ENV, timeout=60
    )
    assert done.returncode == exit_codes.BAD_INPUT
    assert "run_id 'another' but the plan is for 'planned'" in done.stderr
    assert "Traceback" not in done.stderr and _processes_mentioning(str(host)) == []
    # the right one is printed as the run id the script goes on with
    fixed = run_yaml.read_text().replace("run_id: another", "run_id: planned")
    run_yaml.write_text(fixed)
    checked = subprocess.run(
        [shutil.which("swarm", path=BIN) or "swarm", "deploy", "check", str(host), str(run_yaml)],
        capture_output=True, text=True, env=ENV, timeout=60,
    )  # fmt: skip
    assert checked.returncode == 0 and checked.stdout.strip() == "planned"


def test_both_scripts_say_when_swarm_is_not_on_path(tmp_path: Path) -> None:
    bare = {**os.environ, "PATH": "/usr/bin:/bin"}
    for script, argv in (
        ("launch_planned_host.sh", [str(tmp_path)]),
        ("launch_host.sh", ["run.yaml", "tcp/127.0.0.1:1", "", "0", "0"]),
    ):
        done = subprocess.run(
            ["bash", str(ROOT / "deploy" / script), *argv],
            capture_output=True,
            text=True,
            env=bare,
            timeout=30,
        )
        assert done.returncode == exit_codes.BAD_INPUT, script
        assert "no swarm on PATH" in done.stderr and "unbound variable" not in done.stderr, script


def test_the_plain_script_waits_for_its_router_and_ends_with_its_agents(
    tmp_path: Path, model_file: Path
) -> None:
    port = free_port()
    run_yaml = tmp_path / "run.yaml"
    run_yaml.write_text(dump_yaml_config(run_config(model_file, agents=3, steps=30, run_id="plain-script")))
    log = (tmp_path / "host.log").open("wb")
    host = subprocess.Popen(
        ["bash", str(ROOT / "deploy" / "launch_host.sh"), str(run_yaml), f"tcp/127.0.0.1:{port}", "", "0",
         "2"],
        stdout=log, stderr=log, env=ENV, start_new_session=True,
    )  # fmt: skip
    try:
        # the sim connects to the script's router, so it starts once that router listens
        deadline = time.monotonic() + 60.0
        while b"router READY" not in (tmp_path / "host.log").read_bytes():
            assert host.poll() is None and time.monotonic() < deadline, (tmp_path / "host.log").read_text()
            time.sleep(0.05)
        sim = subprocess.run(
            [sys.executable, "-m", "sim_server", "--config", str(run_yaml), "--out", str(tmp_path / "run"),
             "--connect", f"tcp/127.0.0.1:{port}"],
            capture_output=True, text=True, env=ENV, timeout=120,
        )  # fmt: skip
        assert sim.returncode == exit_codes.OK, sim.stderr[-2000:]
        # every agent was there from the first step (none died before the router listened) ...
        assert "agents lost" not in sim.stdout
        # ... and the script followed its agents out after the run's STOP, by itself
        assert host.wait(timeout=30) == exit_codes.OK, (tmp_path / "host.log").read_text()[-2000:]
    finally:
        if host.poll() is None:
            os.killpg(host.pid, 9)
    assert outliving(set(_processes_mentioning(str(run_yaml))), within=10) == set()


def test_a_closed_pipe_is_quiet_and_says_so_in_its_exit_code(tmp_path: Path) -> None:
    log = tmp_path / "router.log"
    # the router's words for a refused put (the format count_denials reads), on 20000 keys
    line = (
        "TRACE ThreadId(7) zenoh::net::routing::interceptor::access_control: 0123abcd on "
        "Tls(CertCommonName(agent-1)) is unauthorized to Put (ingress) on swarm/x/data/agg/{i}\n"
    )
    log.write_text("".join(line.format(i=i) for i in range(20000)))
    swarm = shutil.which("swarm", path=BIN) or "swarm"
    done = subprocess.run(
        f"set -o pipefail; '{swarm}' deploy denials '{log}' | head -1",
        shell=True, capture_output=True, text=True, env=ENV, timeout=60, executable="/bin/bash",
    )  # fmt: skip
    assert "Traceback" not in done.stderr and "BrokenPipe" not in done.stderr, done.stderr
    assert len(done.stdout.splitlines()) == 1 and "agent-1: Put on swarm/x/data/agg/" in done.stdout
    assert done.returncode == exit_codes.PIPE_CLOSED  # its 20000 lines met a closed pipe
