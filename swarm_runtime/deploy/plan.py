"""Secured deployments: a host map becomes per-host router configs, per-process credentials and an ACL.

``swarm deploy plan HOSTMAP --out DIR`` writes, for every host of the map, a Zenoh JSON5 file
for its router (mutual TLS, a user/password dictionary, access control) and one per process
that runs there (the sim, each agent, a coordinator): each process gets its own certificate
(common name = its identity) and its own password. The router's access control denies
everything not granted; each identity is granted exactly the keys its role needs, taken from
:mod:`swarm_runtime.comm.keys` (agent i may put only its aggregates, actions, acks and
reports, and declare only its own liveliness token; only the sim puts observations, RESET,
END and STOP; only the coordinator puts jobs and serves a training round's weights; worker w
puts only under its own swarm's keys and its own registration and results). Certificates come
from ``cryptography``; nothing here is hand-rolled crypto. A router may forward what the processes
it serves may send, nothing more; a host's folder holds its router's credential and its own
processes' (certificates, passwords, message keys ``NAME.msgkey``: comm/auth.py), never another
host's.

Liveliness is bound to credentials by the same ACL: only agent i's certificate may declare
agent i's token, so in a planned deployment a token on that key is agent i's own (Zenoh does
not tell a subscriber which session declared a token; the router's check is where the binding
lives). :func:`count_denials` reads what the router refused from its log.
"""

from __future__ import annotations

import datetime
import ipaddress
import json
import os
import re
import secrets
from collections import Counter
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pydantic import Field, model_validator

from swarm_runtime.comm.auth import Key, TeamKeys, host_key, worker_key, write_key_file
from swarm_runtime.comm.keys import ROOT, CoordinatorKeys, HostKeys, RunKeys, check_run_id, check_worker_id
from swarm_runtime.config import FrozenModel

if TYPE_CHECKING:
    from swarm_runtime.run_config import RunConfig

CERT_DAYS = 365
HOSTS_PREFIX = f"{ROOT}/host/**"
"""Every host daemon's keys (swarm/host/{host}/…): the launcher and the routers hear them all."""


class HostSpec(FrozenModel):
    """One host of a deployment."""

    name: str = Field(pattern=r"^[A-Za-z0-9_-]{1,40}$", description="Host name used for its folder.")
    address: str = Field(description="Address its router listens on and other hosts reach it at.")
    port: int = Field(default=7447, ge=1, le=65535, description="Its router's TLS port.")
    sim: bool = Field(default=False, description="Whether the simulation server runs here.")
    agents: list[int] = Field(default_factory=list, description="Agent ids whose processes run here.")
    coordinator: bool = Field(default=False, description="Whether the trainer coordinator runs here.")
    workers: list[str] = Field(
        default_factory=list,
        description=(
            "Coordinator workers (``swarm worker --worker-id W``) that run here; a worker's sim and "
            "agents are its own children and share its credential."
        ),
    )


class HostMap(FrozenModel):
    """Which process runs on which host (YAML; ``deploy/hosts.example.yaml``)."""

    run_id: str = Field(description="The run whose keys the ACL grants.")
    agents: int = Field(default=0, ge=0, description="Team size N of a swarm run (agent ids 0 … N − 1).")
    hosts: list[HostSpec] = Field(min_length=1)
    hub: str | None = Field(
        default=None,
        description="Host whose router the others connect to (default: the sim's, else the coordinator's).",
    )
    daemons: bool = Field(
        default=False,
        description=(
            "Whether each host runs a `swarm host --plan-dir` daemon (its router with it) and the hub "
            "the launcher, `swarm run --hosts PLAN`: one credential and key for each daemon and for "
            "the launcher, and the ACL rules of the swarm/host/… keys."
        ),
    )
    run: dict[str, Any] | None = Field(
        default=None,
        description=(
            "The run itself, making the map a launch file for `swarm run --hosts FILE`, which then "
            "needs no run options: RunConfig fields (`model`, `steps`, `seed`, `impairment`, …) "
            "but `run_id` and `agents`, which are the map's; `task` defaults to the default task and `mode` "
            "to lockstep, and a relative `model` is relative to the file."
        ),
    )
    lease_ms: int = Field(
        default=10_000,
        ge=500,
        description=(
            "Zenoh link lease: a link silent this long is closed, its routes and liveliness tokens "
            "dropped, and the router reconnects. Shorter notices a partition sooner; each link "
            "sends 4 keep-alives per lease."
        ),
    )

    @model_validator(mode="after")
    def _consistent(self) -> HostMap:
        check_run_id(self.run_id)
        names = [h.name for h in self.hosts]
        if len(set(names)) != len(names):
            raise ValueError("host names must be unique")
        placed = sorted(a for h in self.hosts for a in h.agents)
        if placed != list(range(self.agents)):
            raise ValueError(f"every agent 0 … {self.agents - 1} must run on exactly one host, got {placed}")
        sims, coordinators = sum(h.sim for h in self.hosts), sum(h.coordinator for h in self.hosts)
        if (self.agents > 0) != (sims == 1) or sims > 1:
            raise ValueError("a swarm run needs agents and exactly one host that runs the sim")
        workers = [w for h in self.hosts for w in h.workers]
        for worker in workers:
            check_worker_id(worker)
        if len(set(workers)) != len(workers):
            raise ValueError("worker ids must be unique")
        if coordinators > 1 or bool(workers) != (coordinators == 1):
            raise ValueError("a training run needs workers and exactly one host that runs the coordinator")
        if sims == 0 and coordinators == 0:
            raise ValueError("nothing to deploy: no sim and agents, no coordinator and workers")
        if self.hub is not None and self.hub not in names:
            raise ValueError(f"hub {self.hub!r} is not a host of the map")
        if self.run is not None:
            if self.agents == 0 or {"run_id", "agents"} & set(self.run):
                raise ValueError(
                    "a run: section needs the map's agents, and takes its run_id and agents from it"
                )
            self.run_config()  # a launch file that cannot start fails as it is read
        return self

    def run_config(self, folder: Path | None = None) -> RunConfig | None:
        """The ``run:`` section as a RunConfig (``model`` relative to ``folder``); None without one."""
        from swarm_runtime.run_config import RunConfig
        from swarm_runtime.tasks import DEFAULT_TASK

        if self.run is None:
            return None
        fields = {
            "task": DEFAULT_TASK,
            "mode": "lockstep",
            **self.run,
            "run_id": self.run_id,
            "agents": self.agents,
        }
        if folder is not None and "model" in fields:
            fields["model"] = str((folder / str(fields["model"])).resolve())
        return RunConfig.model_validate(fields)

    @property
    def hub_host(self) -> HostSpec:
        name = self.hub or next(h.name for h in self.hosts if h.sim or h.coordinator)
        return next(h for h in self.hosts if h.name == name)

    def identities(self) -> dict[str, tuple[str, str | None]]:
        """Every credential of the plan: identity → (role, agent id or worker id)."""
        found: dict[str, tuple[str, str | None]] = {}
        for host in self.hosts:
            found[f"router-{host.name}"] = ("router", None)
            if host.sim:
                found["sim"] = ("sim", None)
            found.update({f"agent-{i}": ("agent", str(i)) for i in host.agents})
            if host.coordinator:
                found["coordinator"] = ("coordinator", None)
            found.update({f"worker-{w}": ("worker", w) for w in host.workers})
            if self.daemons:
                found[f"host-{host.name}"] = ("host", host.name)
        if self.daemons:
            found["launcher"] = ("launcher", None)
        return found

    def processes(self, host: HostSpec) -> list[str]:
        """The identities of the processes (not the router) that run on ``host``."""
        return (
            (["sim"] if host.sim else [])
            + [f"agent-{i}" for i in host.agents]
            + (["coordinator"] if host.coordinator else [])
            + [f"worker-{w}" for w in host.workers]
            + ([f"host-{host.name}"] if self.daemons else [])
            + (["launcher"] if self.daemons and host is self.hub_host else [])
        )


# ---------------------------------------------------------------- certificates
def _key() -> Any:
    from cryptography.hazmat.primitives.asymmetric import ec

    return ec.generate_private_key(ec.SECP256R1())


def _name(common_name: str) -> Any:
    from cryptography import x509
    from cryptography.x509.oid import NameOID

    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name)])


def _pem_key(key: Any) -> bytes:
    from cryptography.hazmat.primitives import serialization

    pem: bytes = key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
    )
    return pem


def _pem_cert(cert: Any) -> bytes:
    from cryptography.hazmat.primitives import serialization

    pem: bytes = cert.public_bytes(serialization.Encoding.PEM)
    return pem


class CertificateAuthority:
    """A deployment's own CA: signs one certificate per router and per process."""

    def __init__(self, common_name: str = "swarm-runtime deployment CA") -> None:
        from cryptography import x509
        from cryptography.hazmat.primitives import hashes

        self.key = _key()
        now = datetime.datetime.now(datetime.UTC)
        self.cert = (
            x509.CertificateBuilder()
            .subject_name(_name(common_name))
            .issuer_name(_name(common_name))
            .public_key(self.key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5))
            .not_valid_after(now + datetime.timedelta(days=CERT_DAYS))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(
                x509.KeyUsage(
                    digital_signature=True,
                    key_cert_sign=True,
                    crl_sign=True,
                    content_commitment=False,
                    key_encipherment=False,
                    data_encipherment=False,
                    key_agreement=False,
                    encipher_only=False,
                    decipher_only=False,
                ),
                critical=True,
            )
            .sign(self.key, hashes.SHA256())
        )

    def issue(self, common_name: str, addresses: list[str] = ()) -> tuple[bytes, bytes]:  # type: ignore[assignment]
        """(certificate PEM, key PEM) for ``common_name``, valid as server and client; ``addresses``
        (IPs or DNS names) go into the subject alternative names."""
        from cryptography import x509
        from cryptography.hazmat.primitives import hashes
        from cryptography.x509.oid import ExtendedKeyUsageOID

        key = _key()
        now = datetime.datetime.now(datetime.UTC)
        names: list[x509.GeneralName] = [x509.DNSName(common_name)]
        for address in addresses:
            try:
                names.append(x509.IPAddress(ipaddress.ip_address(address)))
            except ValueError:
                names.append(x509.DNSName(address))
        cert = (
            x509.CertificateBuilder()
            .subject_name(_name(common_name))
            .issuer_name(self.cert.subject)
            .public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5))
            .not_valid_after(now + datetime.timedelta(days=CERT_DAYS))
            .add_extension(x509.SubjectAlternativeName(names), critical=False)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(
                x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                critical=False,
            )
            .sign(self.key, hashes.SHA256())
        )
        return _pem_cert(cert), _pem_key(key)


# ---------------------------------------------------------------- access control
ALL_MESSAGES = [
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "reply",
    "declare_queryable",
    "liveliness_token",
    "declare_liveliness_subscriber",
    "liveliness_query",
]


def _serve(name: str, key_exprs: list[str]) -> list[dict[str, Any]]:
    """Answering queries on ``key_exprs``: declaring the queryable and sending its replies, and
    being sent the queries (without that egress grant a queryable never hears a query)."""
    return [
        _rule(f"{name}-serve", ["declare_queryable", "reply"], key_exprs, ["ingress"]),
        _rule(f"{name}-asked", ["query"], key_exprs, ["egress"]),
    ]


def _rule(rule_id: str, messages: list[str], key_exprs: list[str], flows: list[str]) -> dict[str, Any]:
    return {
        "id": rule_id,
        "permission": "allow",
        "flows": flows,
        "messages": messages,
        "key_exprs": key_exprs,
    }


def role_rules(
    run_id: str, role: str, member: str | None = None, forwards: Sequence[tuple[str, str | None]] = ()
) -> list[dict[str, Any]]:
    """What one identity may do, as ACL rules ("ingress": what it sends into its router);
    ``member`` is the agent id of an agent, the worker id of a worker. A router forwards: it may
    send what the processes it serves (``forwards``: their roles and members) may send, and
    nothing of its own, so a router's credential is worth no more than its host's processes'."""
    name = f"{role}-{member}" if member is not None else role
    if role != "router":
        # beyond the run's keys: a daemon its own swarm/host/H/…, the launcher every host's
        hears = [f"{HostKeys(str(member)).prefix}/**"] if role == "host" else []
        hears += [HOSTS_PREFIX] if role == "launcher" else []
        return [*_receive_rules(run_id, name, hears), *_sending_rules(run_id, role, member, name)]
    # A router carries the host daemons' traffic only where it serves a daemon or the launcher.
    daemons = any(other_role in ("host", "launcher") for other_role, _ in forwards)
    rules = _receive_rules(run_id, name, [HOSTS_PREFIX] if daemons else [])
    for other_role, other_member in forwards:
        other = f"{other_role}-{other_member}" if other_member is not None else other_role
        rules += _sending_rules(run_id, other_role, other_member, f"{name}-forward-{other}")
    return rules


def _receive_rules(run_id: str, name: str, more: Sequence[str] = ()) -> list[dict[str, Any]]:
    """What any member may receive and watch: deliveries to it pass the router's egress (the run's
    keys, and ``more``: the host-daemon keys for a daemon, the launcher and the routers)."""
    everything = [f"{RunKeys(run_id).prefix}/**", *more]
    return [
        # Deliveries to it, and the declarations that tell its publishers and queriers who listens
        # (without them a client's publisher declared first filters everything out locally).
        _rule(
            f"{name}-receive",
            ["put", "reply", "liveliness_token", "declare_subscriber", "declare_queryable"],
            everything,
            ["egress"],
        ),
        _rule(
            f"{name}-watch",
            ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query", "query"],
            everything,
            ["ingress"],
        ),
    ]


def _sending_rules(run_id: str, role: str, member: str | None, name: str) -> list[dict[str, Any]]:
    """What a process of ``role`` may send: its puts, its liveliness token, the keys it answers."""
    keys, coord = RunKeys(run_id), CoordinatorKeys(run_id)
    if role == "agent":
        assert member is not None
        agent = int(member)
        addressed = f"{keys.aggregate(agent)}/*"  # its aggregates addressed to one agent each
        own = [keys.aggregate(agent), addressed, keys.action(agent), keys.report(agent), keys.ack(agent)]
        return [
            _rule(f"{name}-put", ["put"], own, ["ingress"]),
            _rule(f"{name}-alive", ["liveliness_token"], [keys.alive_agent(agent)], ["ingress"]),
        ]
    if role == "sim":
        puts = [f"{keys.prefix}/data/obs/*", keys.reset, keys.end, keys.stop]
        return [
            _rule(f"{name}-put", ["put"], puts, ["ingress"]),
            _rule(f"{name}-alive", ["liveliness_token"], [keys.alive_sim], ["ingress"]),
            *_serve(name, [f"{keys.prefix}/ctl/weights/**"]),
        ]
    if role == "coordinator":
        return [
            _rule(f"{name}-put", ["put"], [f"{coord.prefix}/job/*"], ["ingress"]),
            *_serve(name, [f"{coord.prefix}/weights/**"]),
        ]
    if role == "worker":
        assert member is not None
        # A worker's sim and agents are its children on one host and share its credential: its
        # own swarm's keys are all theirs; towards the coordinator it registers and answers.
        swarm = f"{RunKeys(run_id, member).prefix}/**"
        return [
            _rule(f"{name}-put", ["put"], [swarm, coord.result(member)], ["ingress"]),
            _rule(f"{name}-alive", ["liveliness_token"], [swarm, coord.worker(member)], ["ingress"]),
            *_serve(name, [swarm, coord.info(member)]),
        ]
    if role == "host":
        assert member is not None
        host = HostKeys(member)
        return [
            _rule(f"{name}-put", ["put"], [host.events], ["ingress"]),
            _rule(f"{name}-alive", ["liveliness_token"], [host.alive], ["ingress"]),
            *_serve(name, [host.info, f"{host.prefix}/result/**"]),
        ]
    if role == "launcher":
        any_host = f"{ROOT}/host/*"
        return [
            _rule(f"{name}-put", ["put"], [f"{any_host}/launch", f"{any_host}/stop"], ["ingress"]),
            _rule(f"{name}-alive", ["liveliness_token"], [f"{any_host}/launcher/*"], ["ingress"]),
            *_serve(name, [f"{any_host}/model/**"]),
        ]
    raise ValueError(f"unknown role {role!r}")


def access_control(
    run_id: str,
    identities: dict[str, tuple[str, str | None]],
    forwards: dict[str, list[tuple[str, str | None]]] | None = None,
) -> dict[str, Any]:
    """The router's ``access_control`` block: deny by default; each identity (a certificate common
    name, also its user name) gets its role's rules; ``forwards`` names, per router identity, the
    processes whose messages it forwards (default: none)."""
    rules, subjects, policies = [], [], []
    forwards = forwards or {}
    for identity, (role, member) in sorted(identities.items()):
        own = role_rules(run_id, role, member, forwards.get(identity, []))
        for rule in own:
            rule["id"] = f"{identity}:{rule['id']}"
        rules += own
        subject: dict[str, Any] = {"id": identity, "cert_common_names": [identity]}
        if role != "router":
            # A process logs in to its router with both; between routers only the side that
            # connects sends a password, so a router is known by its (CA-signed) certificate.
            subject["usernames"] = [identity]
        subjects.append(subject)
        policies.append({"rules": [r["id"] for r in own], "subjects": [identity]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


DENIAL_LOG = "zenoh::net::routing::interceptor::access_control=trace"
"""``RUST_LOG`` for a router that logs every message its access control refuses."""

_VERDICT = re.compile(
    r"ThreadId\((\d+)\).*?access_control: (?:Using cached result: )?([0-9a-f]+) "
    r"(?:on \S*?CertCommonName\(([^)]*)\)\S* )?is (authorized|unauthorized) to (.+?) "
    r"\((ingress|egress)\) on (\S+)"
)
_CACHING = re.compile(r"ThreadId\((\d+)\).*caching permissions for `([^`]*)`")


def count_denials(log_text: str) -> Counter[tuple[str, str, str]]:
    """(identity, message, key) → how often a router refused it, read from a log written with
    ``RUST_LOG`` = :data:`DENIAL_LOG` (ingress refusals only: what a member tried to send).

    When a key is first declared the router evaluates, and logs, every message type on it
    once ("caching permissions for …"); those verdicts are not attempts and are not counted.
    """
    found: Counter[tuple[str, str, str]] = Counter()
    caching: dict[str, str] = {}  # thread → the key whose permissions it is evaluating
    identity_of: dict[str, str] = {}  # session id → certificate name (a cached verdict names only the id)
    for line in re.sub(r"\x1b\[[0-9;]*m", "", log_text).splitlines():
        if started := _CACHING.search(line):
            caching[started[1]] = started[2]
            continue
        verdict = _VERDICT.search(line)
        if verdict is None:
            continue
        thread, zid, identity, outcome, message, flow, key = verdict.groups()
        if identity:
            identity_of[zid] = identity
        identity = identity_of.get(zid, "")
        if caching.get(thread) == key and "Using cached result" not in line:
            continue  # one of the evaluations that follow a "caching permissions" line
        caching.pop(thread, None)
        if outcome == "unauthorized" and flow == "ingress" and identity:
            found[(identity, message, key)] += 1
    return found


# ---------------------------------------------------------------- the plan
def _write(path: Path, data: bytes, private: bool = False) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)
    if private:
        os.chmod(path, 0o600)


def _json5(path: Path, config: dict[str, Any], private: bool = False) -> None:
    _write(path, (json.dumps(config, indent=2) + "\n").encode(), private)


def router_forwards(hosts: HostMap) -> dict[str, list[tuple[str, str | None]]]:
    """Per router identity, the processes whose messages it forwards: a spoke's, its own host's;
    the hub's, every host's (it relays between the spokes)."""
    identities = hosts.identities()
    hub = hosts.hub_host
    found: dict[str, list[tuple[str, str | None]]] = {}
    for host in hosts.hosts:
        served = (
            hosts.processes(host) if host is not hub else [n for h in hosts.hosts for n in hosts.processes(h)]
        )
        found[f"router-{host.name}"] = [identities[name] for name in served]
    return found


def process_keys(hosts: HostMap) -> dict[str, Key]:
    """Each process's message key (comm/auth.py), from one run key, one coordinator key and one
    launcher key: the sim holds the run key, agent i its own derived one, the coordinator its key,
    worker w its own, the launcher its key and host daemon h its own."""
    run_key, coordinator, launcher = Key.generate(), Key.generate(), Key.generate()
    team = TeamKeys(run_key)
    keys: dict[str, Key] = {}
    for identity, (role, member) in hosts.identities().items():
        if role == "sim":
            keys[identity] = run_key
        elif role == "agent":
            keys[identity] = team.agent(int(str(member)))
        elif role == "coordinator":
            keys[identity] = coordinator
        elif role == "worker":
            keys[identity] = worker_key(coordinator, str(member))
        elif role == "launcher":
            keys[identity] = launcher
        elif role == "host":
            keys[identity] = host_key(launcher, str(member))
    return keys


def write_plan(hosts: HostMap, out: Path, root: Path | None = None) -> dict[str, Any]:
    """Write every host's files under ``out/{host}/``; returns a summary (what runs where).

    ``root`` is where ``out`` will lie on the hosts (default: ``out`` itself); the configs name
    their certificate files under it.
    """
    out = Path(out)
    root = Path(root) if root is not None else out.resolve()
    ca = CertificateAuthority()
    _write(out / "ca" / "ca.pem", _pem_cert(ca.cert))
    _write(out / "ca" / "ca.key", _pem_key(ca.key), private=True)
    hub = hosts.hub_host
    identities = hosts.identities()
    passwords = {identity: secrets.token_urlsafe(24) for identity in identities}
    acl = access_control(hosts.run_id, identities, router_forwards(hosts))
    message_keys = process_keys(hosts)
    link_tx = {"lease": hosts.lease_ms, "keep_alive": 4}  # every link, routers' and clients' alike
    summary: dict[str, Any] = {"run_id": hosts.run_id, "hub": hub.name, "hosts": {}}
    for host in hosts.hosts:
        folder = out / host.name
        where = root / host.name
        endpoint = f"tls/{host.address}:{host.port}"
        router = f"router-{host.name}"
        cert, key = ca.issue(router, [host.address, "localhost", "127.0.0.1"])
        _write(folder / f"{router}.pem", cert)
        _write(folder / f"{router}.key", key, private=True)
        _write(folder / "ca.pem", _pem_cert(ca.cert))
        # The passwords this router checks: its own processes', and at the hub the routers that
        # connect to it; never another host's processes'.
        checked = hosts.processes(host) + (
            [f"router-{h.name}" for h in hosts.hosts if h is not hub] if host is hub else []
        )
        dictionary = "".join(f"{identity}:{passwords[identity]}\n" for identity in sorted(checked))
        _write(folder / "credentials.txt", dictionary.encode(), private=True)
        tls = {
            "root_ca_certificate": str(where / "ca.pem"),
            "enable_mtls": True,
            "verify_name_on_connect": False,
        }
        router_config: dict[str, Any] = {
            "mode": "router",
            "listen": {"endpoints": [endpoint]},
            "connect": {
                "endpoints": [] if host is hub else [f"tls/{hub.address}:{hub.port}"],
                # A router keeps reconnecting to the hub: a partition heals without a restart.
                "timeout_ms": -1,
                "exit_on_failure": False,
                "retry": {"period_init_ms": 250, "period_max_ms": 2000, "period_increase_factor": 2},
            },
            "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
            "transport": {
                "link": {
                    "tx": link_tx,
                    "tls": {
                        **tls,
                        "listen_certificate": str(where / f"{router}.pem"),
                        "listen_private_key": str(where / f"{router}.key"),
                        "connect_certificate": str(where / f"{router}.pem"),
                        "connect_private_key": str(where / f"{router}.key"),
                    },
                },
                "auth": {
                    "usrpwd": {
                        "user": router,
                        "password": passwords[router],
                        "dictionary_file": str(where / "credentials.txt"),
                    }
                },
            },
            "access_control": acl,
        }
        _json5(folder / "router.json5", router_config, private=True)
        for name in hosts.processes(host):
            cert, key = ca.issue(name)
            _write(folder / f"{name}.pem", cert)
            _write(folder / f"{name}.key", key, private=True)
            write_key_file(folder / f"{name}.msgkey", message_keys[name])
            client = {
                "mode": "client",
                "connect": {"endpoints": [endpoint]},
                "transport": {
                    "link": {
                        "tx": link_tx,
                        "tls": {
                            **tls,
                            "connect_certificate": str(where / f"{name}.pem"),
                            "connect_private_key": str(where / f"{name}.key"),
                        },
                    },
                    "auth": {"usrpwd": {"user": name, "password": passwords[name]}},
                },
            }
            _json5(folder / f"{name}.json5", client, private=True)
        summary["hosts"][host.name] = {"router": endpoint, "processes": hosts.processes(host)}
        # What a host's launcher needs to know, in the folder that host gets.
        launcher = {"run_id": hosts.run_id, "host": host.name, **summary["hosts"][host.name]}
        _json5(folder / "host.json", launcher)
    _json5(out / "plan.json", summary)
    return summary
