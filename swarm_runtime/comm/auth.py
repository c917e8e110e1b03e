"""Message authentication: one secret per identity, an HMAC tag on every control and loop message.

A run without TLS and access control lets anyone who reaches its router read and put on every
key. The tags below make a forgery detectable without a secured network: each identity holds
one secret, and a message counts only with the tag of the secret its sender's role holds.

The secrets form a tree, so no identity holds another's (but for those it derives itself):

- a run: the simulation server holds the run key R; agent i holds only
  ``A_i = HMAC(R, "agent/i")``, which the sim derives when it needs it;
- a training: the coordinator holds C; worker w holds only ``W_w = HMAC(C, "worker/w")``,
  and W_w is the run key of that worker's own swarm (its sim and agents, as above).

Unicast (agent → sim, sim → one agent, worker ↔ coordinator): ``payload ‖ tag`` with
``tag = HMAC-SHA256(secret, key expression ‖ 0 ‖ payload)[:16]``: the key expression is part of
what is signed, so a tagged message cannot be moved to another key. Broadcast (RESET, END,
STOP from the sim to its M agents): ``payload ‖ tag_0 … tag_{M−1} ‖ M`` (M as two bytes), one
tag per agent under that agent's secret. Replays within a run are refused by the messages' own
episode, nonce and step rules; a replay from another run carries another run's tags.

HMAC-SHA256 from the standard library (``hmac.digest``, OpenSSL's one-shot), not a crypto
package: it is one call per message. Secrets reach a process through the environment variable
:data:`KEY_ENV` (a launcher's children; never on a command line, which every user of a host can
read) or a file (``--key-file``, written by ``swarm deploy plan``). Without a secret a process
runs unauthenticated: the episode rules still refuse what can be told apart without one
(docs/deploy.md, "Threat model").
"""

from __future__ import annotations

import argparse
import hmac
import os
import secrets
from pathlib import Path

from swarm_runtime.comm.messages import DecodeError

KEY_ENV = "SWARM_KEY"
"""Environment variable that hands a process its secret (hex)."""

TAG_BYTES = 16
SECRET_BYTES = 32
MAX_RECIPIENTS = 4096
"""Most tags one broadcast carries (a swarm's agent processes)."""


class Key:
    """One identity's secret: tags and checks its messages, derives its subordinates' secrets."""

    __slots__ = ("_secret",)

    def __init__(self, secret: bytes) -> None:
        if len(secret) != SECRET_BYTES:
            raise ValueError(f"a key is {SECRET_BYTES} bytes, not {len(secret)}")
        self._secret = secret

    @classmethod
    def generate(cls) -> Key:
        return cls(secrets.token_bytes(SECRET_BYTES))

    @classmethod
    def from_hex(cls, text: str) -> Key:
        try:
            return cls(bytes.fromhex(text.strip()))
        except ValueError as exc:
            raise ValueError(f"not a key ({SECRET_BYTES * 2} hex digits): {exc}") from None

    def hex(self) -> str:
        return self._secret.hex()

    def derive(self, label: str) -> Key:
        """The secret of the subordinate identity ``label`` (``agent/3``, ``worker/w``)."""
        return Key(hmac.digest(self._secret, b"swarm-derive\x00" + label.encode(), "sha256"))

    def tag(self, key_expr: str, payload: bytes) -> bytes:
        return hmac.digest(self._secret, key_expr.encode() + b"\x00" + payload, "sha256")[:TAG_BYTES]

    def seal(self, key_expr: str, payload: bytes) -> bytes:
        """``payload`` with its tag, for ``key_expr``."""
        return payload + self.tag(key_expr, payload)

    def open(self, key_expr: str, sealed: bytes) -> bytes:
        """The payload of a sealed message on ``key_expr``; DecodeError ``unauthenticated`` unless
        its tag is this secret's."""
        payload, tag = sealed[:-TAG_BYTES], sealed[-TAG_BYTES:]
        if len(sealed) < TAG_BYTES or not hmac.compare_digest(tag, self.tag(key_expr, payload)):
            raise DecodeError("unauthenticated")
        return payload

    def encrypt(self, key_expr: str, plaintext: bytes) -> bytes:
        """``plaintext`` encrypted and authenticated for ``key_expr`` (AES-256-GCM under a key
        derived from this one, a fresh nonce in front): for secrets a launcher hands a host, which
        an eavesdropper must not read even on a network without TLS."""
        from cryptography.hazmat.primitives.ciphers.aead import AESGCM

        nonce = secrets.token_bytes(12)
        return nonce + AESGCM(self.derive("encrypt")._secret).encrypt(nonce, plaintext, key_expr.encode())

    def decrypt(self, key_expr: str, sealed: bytes) -> bytes:
        """Inverse of :meth:`encrypt`; DecodeError ``unauthenticated`` for anything else."""
        from cryptography.exceptions import InvalidTag
        from cryptography.hazmat.primitives.ciphers.aead import AESGCM

        try:
            return AESGCM(self.derive("encrypt")._secret).decrypt(sealed[:12], sealed[12:], key_expr.encode())
        except (InvalidTag, ValueError):
            raise DecodeError("unauthenticated") from None

    def __repr__(self) -> str:  # never print a secret
        return "Key(…)"


class TeamKeys:
    """The sim's side of its swarm: the run key and each agent's secret derived from it (cached)."""

    def __init__(self, run_key: Key) -> None:
        self.run_key = run_key
        self._agents: dict[int, Key] = {}

    def agent(self, agent: int) -> Key:
        found = self._agents.get(agent)
        if found is None:
            found = self._agents[agent] = self.run_key.derive(f"agent/{agent}")
        return found

    def open_from(self, sender: int | None, team: int, key_expr: str, sealed: bytes) -> bytes:
        """The payload of agent ``sender``'s message on ``key_expr`` (the sender its key names);
        DecodeError ``sender_mismatch`` for a key that names no agent of 0 … ``team`` − 1,
        ``unauthenticated`` without that agent's tag."""
        if sender is None or not 0 <= sender < team:
            raise DecodeError("sender_mismatch")
        return self.agent(sender).open(key_expr, sealed)

    def broadcast(self, key_expr: str, payload: bytes, recipients: int) -> bytes:
        """``payload`` with one tag for each of agents 0 … ``recipients`` − 1."""
        if not 0 < recipients <= MAX_RECIPIENTS:
            raise ValueError(f"a broadcast goes to 1 … {MAX_RECIPIENTS} agents, not {recipients}")
        tags = b"".join(self.agent(i).tag(key_expr, payload) for i in range(recipients))
        return payload + tags + recipients.to_bytes(2, "big")


def open_broadcast(key: Key, agent: int, key_expr: str, sealed: bytes) -> bytes:
    """Agent ``agent``'s check of a broadcast sealed by :meth:`TeamKeys.broadcast`."""
    if len(sealed) < 2:
        raise DecodeError("unauthenticated")
    recipients = int.from_bytes(sealed[-2:], "big")
    start = len(sealed) - 2 - TAG_BYTES * recipients
    if agent >= recipients or start < 0:
        raise DecodeError("unauthenticated", "no tag for this agent")
    payload = sealed[:start]
    tag = sealed[start + TAG_BYTES * agent : start + TAG_BYTES * (agent + 1)]
    if not hmac.compare_digest(tag, key.tag(key_expr, payload)):
        raise DecodeError("unauthenticated")
    return payload


def worker_key(coordinator: Key, worker: str) -> Key:
    """Worker ``worker``'s secret under a coordinator's."""
    return coordinator.derive(f"worker/{worker}")


def host_key(launcher: Key, host: str) -> Key:
    """Host daemon ``host``'s secret under a launcher's (``swarm deploy host-key``)."""
    return launcher.derive(f"host/{host}")


def read_key_file(path: Path) -> Key:
    try:
        return Key.from_hex(Path(path).read_text())
    except OSError as exc:
        raise ValueError(f"{path}: {exc.strerror or exc}") from None
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None


def key_from_environment(key_file: Path | None = None) -> Key | None:
    """This process's secret: from ``key_file`` if given, else from :data:`KEY_ENV` (taken out of
    the environment, so no child inherits it by accident); None: unauthenticated."""
    text = os.environ.pop(KEY_ENV, None)
    if key_file is not None:
        return read_key_file(key_file)
    if text is None or not text.strip():
        return None
    try:
        return Key.from_hex(text)
    except ValueError as exc:
        raise ValueError(f"{KEY_ENV}: {exc}") from None


def add_key_argument(parser: argparse.ArgumentParser) -> None:
    """``--key-file``: the process's secret (else the environment's, else none)."""
    parser.add_argument(
        "--key-file",
        type=Path,
        default=None,
        metavar="FILE",
        help=(
            f"this process's message key (hex; swarm deploy plan writes one per process); default: "
            f"${KEY_ENV}, as a launcher hands it; without either, messages are not authenticated"
        ),
    )


def with_key(env: dict[str, str], key: Key | None) -> dict[str, str]:
    """A child's environment that hands it ``key`` (and no other), or none."""
    env = {k: v for k, v in env.items() if k != KEY_ENV}
    if key is not None:
        env[KEY_ENV] = key.hex()
    return env


def write_key_file(path: Path, key: Key) -> None:
    """A secret on disk, readable by its owner only."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as handle:
        handle.write(key.hex() + "\n")
    os.chmod(path, 0o600)
