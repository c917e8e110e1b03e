"""What the coordinator lets into a DAgger round's dataset: a worker's result is screened first.

No network: results are built as a worker builds them (``result_blob``, ``chunk_payloads``) and
handed to the coordinator's result handler with a job book, as its Zenoh callback would.
"""

from __future__ import annotations

import io
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from swarm_runtime.comm.blobs import Assembler, chunk_payloads
from swarm_runtime.comm.session import ZenohOptions
from swarm_runtime.nodes.coordinator import Coordinator
from swarm_runtime.nodes.worker import result_blob
from swarm_runtime.tasks import get_task
from swarm_runtime.train.coordinator import ExpectedResult, read_result
from swarm_runtime.train.jobs import Job, JobBook, JobsFailed

STEPS = 4
AGENTS = 3
DIGEST = "ab" * 32


def short(name: str) -> Any:
    default = get_task(name)
    return get_task(name, default.config.replace(duration=STEPS * default.config.time_step))


def rolled_out(task: Any, seed: int = 0) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """A job's initial state and the arrays of its trajectory, as a worker sends them (the
    expert's labels are zeros here: the motion expert solves an MPC per step)."""
    initial = task.sample_initial_states(AGENTS, 1, np.random.default_rng(seed))
    rollout = task.rollout(
        initial, lambda state, obs, adj, t: np.zeros((1, AGENTS, task.output_features)), record_expert=False
    )
    arrays = {f"state.{k}": v for k, v in rollout.states.arrays().items()}
    arrays.update(
        observations=rollout.observations,
        actions=rollout.actions,
        expert_actions=np.zeros_like(rollout.actions),
    )
    return initial.arrays(), arrays


@pytest.fixture(scope="module")
def task() -> Any:
    return short("flocking")


@pytest.fixture(scope="module")
def trajectory(task: Any) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    return rolled_out(task)


def expected(task: Any, initial: dict[str, np.ndarray]) -> ExpectedResult:
    return ExpectedResult.of(task, initial)


def test_a_real_trajectory_fits_its_job(task: Any, trajectory: Any) -> None:
    initial, arrays = trajectory
    assert task.horizon_steps == STEPS
    assert expected(task, initial).problem(arrays) is None


@pytest.mark.parametrize(
    ("change", "reason"),
    [
        (lambda a: a.pop("expert_actions"), "expert_actions is missing"),
        # a team of one agent fewer: stacks wrongly or not at all
        (lambda a: a.update(observations=a["observations"][:, :, :-1]), "observations has shape"),
        # one step short: the positions must be the horizon plus the start
        (lambda a: a.update({"state.positions": a["state.positions"][:, :-1]}), "state.positions has shape"),
        (lambda a: a["expert_actions"].__setitem__((0, 1, 0, 0), np.nan), "not finite"),
        (lambda a: a["observations"].__setitem__((0, 2, 1, 3), np.inf), "not finite"),
        (lambda a: a.update(observations=a["observations"].astype(str)), "not numbers"),
        (lambda a: a["state.positions"].__setitem__((0, 0, 0, 0), 99.0), "initial state"),
        (lambda a: a["state.leader"].__setitem__((0, 0), 2), "initial state (state.leader"),
        # finite in float64, inf in the float32 training reads
        (lambda a: a["expert_actions"].__setitem__((0, 1, 0, 0), 1e39), "in float32"),
        (lambda a: a["observations"].__setitem__((0, 1, 0, 0), -1e39), "in float32"),
        # a label beyond what the task's actuators can do (flocking: 5 m/s² per axis)
        (lambda a: a["expert_actions"].__setitem__((0, 1, 0, 0), 7.0), "beyond the task's action bound 5"),
    ],
)
def test_a_result_that_is_not_the_jobs_trajectory_is_refused(
    task: Any, trajectory: Any, change: Any, reason: str
) -> None:
    initial, arrays = trajectory
    changed = {k: v.copy() for k, v in arrays.items()}
    change(changed)
    problem = expected(task, initial).problem(changed)
    assert problem is not None and reason in problem


def test_arrays_that_are_the_episodes_have_no_time_axis_and_must_equal_the_start() -> None:
    # motion's goals, obstacles and RRT paths are the episode's: stacked over time they stay
    # (1, …), and a result with other goals did not run this job
    motion = short("motion")
    initial, arrays = rolled_out(motion)
    assert arrays["state.goals"].shape == initial["goals"].shape
    assert arrays["state.positions"].shape[:2] == (1, STEPS + 1)
    assert expected(motion, initial).problem(arrays) is None
    other_goals = dict(arrays, **{"state.goals": arrays["state.goals"] + 1.0})
    assert "initial state (state.goals differs)" in str(expected(motion, initial).problem(other_goals))
    timed = dict(arrays, **{"state.goals": np.repeat(arrays["state.goals"][:, None], STEPS + 1, axis=1)})
    assert "state.goals has shape" in str(expected(motion, initial).problem(timed))


def test_only_a_later_step_may_differ_from_the_start(task: Any, trajectory: Any) -> None:
    initial, arrays = trajectory
    moved = {k: v.copy() for k, v in arrays.items()}
    moved["state.positions"][0, 1:] += 0.5  # later steps are the rollout's business
    assert expected(task, initial).problem(moved) is None


def test_bytes_that_are_not_a_result_raise_value_error(trajectory: Any) -> None:
    _, arrays = trajectory
    blob = result_blob(arrays, {"job": "j0"})
    assert read_result(blob)[1] == {"job": "j0"}
    corrupted = blob[:60] + bytes(40) + blob[100:]  # a zip whose CRC fails
    for data in (corrupted, blob[: len(blob) // 2], b"PK\x03\x04junk", b"", b"\x93NUMPY"):
        with pytest.raises(ValueError, match="not a result file"):
            read_result(data)
    buffer = io.BytesIO()
    np.savez(buffer, observations=np.zeros(2), meta=np.array("[1, 2]"))
    with pytest.raises(ValueError, match="not a JSON object"):
        read_result(buffer.getvalue())
    buffer = io.BytesIO()
    np.savez(buffer, observations=np.zeros(2))
    with pytest.raises(ValueError, match="not a result file"):
        read_result(buffer.getvalue())


class Round:
    """One job handed to worker ``w0``, and the coordinator's handler for its result topic."""

    def __init__(self, task: Any, initial: dict[str, np.ndarray]) -> None:
        self.coordinator = Coordinator("results-test", ZenohOptions(), progress=False)
        self.book = JobBook([Job("j0", AGENTS)], job_timeout_s=60.0, clock=lambda: 0.0)
        self.book.worker_up("w0", AGENTS)
        assert [(w, j.id, a) for w, j, a in self.book.assignments()] == [("w0", "j0", 0)]
        self.assembler = Assembler(self.coordinator.counters)
        self.expected = ExpectedResult.of(task, initial)
        self.kept: list[str] = []

    def send(self, blob: bytes, blob_id: str = "j0#0", worker: str = "w0") -> bool:
        done = False
        for chunk in chunk_payloads(blob_id, blob):
            done = self.coordinator.on_result(
                worker,
                chunk,
                self.assembler,
                self.book,
                DIGEST,
                lambda job_id, data: self.kept.append(job_id),
                lambda job_id, arrays, meta: self.expected.problem(arrays),
            )
        return done

    def counts(self) -> dict[str, int]:
        return self.coordinator.counters.as_dict()


def meta(job: str = "j0", attempt: int = 0, worker: str = "w0", digest: str = DIGEST) -> dict[str, Any]:
    return {"job": job, "attempt": attempt, "worker": worker, "weights_sha256": digest}


def test_the_jobs_own_result_is_kept(task: Any, trajectory: Any) -> None:
    initial, arrays = trajectory
    round_ = Round(task, initial)
    assert round_.send(result_blob(arrays, meta()))
    assert round_.kept == ["j0"] and round_.book.complete


def test_a_corrupt_result_with_a_matching_hash_is_counted_not_fatal(task: Any, trajectory: Any) -> None:
    initial, arrays = trajectory
    round_ = Round(task, initial)
    blob = result_blob(arrays, meta())
    assert not round_.send(blob[:60] + bytes(40) + blob[100:])
    assert round_.counts()["results_unreadable"] == 1
    assert round_.kept == []
    assert round_.send(blob)  # the real one still counts
    assert round_.kept == ["j0"]


@pytest.mark.parametrize(
    "wrong",
    [meta(attempt=1), meta(job="j1"), meta(worker="w1"), meta(digest="cd" * 32)],
    ids=["attempt", "job", "worker", "weights"],
)
def test_a_result_whose_meta_names_another_attempt_job_worker_or_weights_is_ignored(
    task: Any, trajectory: Any, wrong: dict[str, Any]
) -> None:
    initial, arrays = trajectory
    round_ = Round(task, initial)
    assert not round_.send(result_blob(arrays, wrong))
    assert round_.counts()["results_mismatched"] == 1
    assert round_.kept == [] and not round_.book.queue  # the worker still holds the job
    assert round_.book.workers["w0"].job == "j0"


def test_a_wrong_trajectory_is_refused_and_its_job_queued_again_until_the_round_fails(
    task: Any, trajectory: Any
) -> None:
    initial, arrays = trajectory
    round_ = Round(task, initial)
    short = {k: v[:, :-1] for k, v in arrays.items()}
    assert not round_.send(result_blob(short, meta()))
    assert round_.counts()["results_refused"] == 1
    assert round_.kept == [] and list(round_.book.queue) == ["j0"] and not round_.book.complete
    assert round_.book.jobs["j0"].failures[-1].startswith("w0: result refused: state.positions has shape")
    for attempt in (1, 2):
        assert [(w, a) for w, _, a in round_.book.assignments()] == [("w0", attempt)]
        if attempt == 1:
            assert not round_.send(result_blob(short, meta(attempt=1)), "j0#1")
        else:
            with pytest.raises(JobsFailed, match="result refused"):
                round_.send(result_blob(short, meta(attempt=2)), "j0#2")
    assert round_.kept == []


def test_labels_at_the_action_bound_fit(task: Any, trajectory: Any) -> None:
    initial, arrays = trajectory
    at_bound = {**arrays, "expert_actions": np.full_like(arrays["expert_actions"], -5.0)}
    assert expected(task, initial).problem(at_bound) is None


def test_a_result_or_failure_from_a_worker_not_given_the_attempt_is_ignored(
    task: Any, trajectory: Any
) -> None:
    from swarm_runtime.comm.messages import JobFailedMsg, encode

    initial, arrays = trajectory
    round_ = Round(task, initial)
    # an eavesdropper sends the job's result under its own id, with a meta that matches it
    assert not round_.send(result_blob(arrays, meta(worker="nobody")), worker="nobody")
    assert round_.book.counts["results_not_holder"] == 1 and round_.kept == []
    for _ in range(3):  # three forged failures used to abort the training
        failed = encode(JobFailedMsg(job="j0", attempt=0, reason="forged"))
        round_.coordinator.on_result(
            "nobody", failed, round_.assembler, round_.book, DIGEST, lambda *a: None, lambda *a: None
        )
    assert round_.book.counts["failures_not_holder"] == 3 and round_.book.jobs["j0"].failures == []
    assert round_.send(result_blob(arrays, meta()))  # the holder's own
    assert round_.kept == ["j0"]


class _Reply:
    def __init__(self, payload: bytes) -> None:
        self.ok = type("Sample", (), {"payload": type("Bytes", (), {"to_bytes": lambda _self: payload})()})()


class _Session:
    """Answers the registration query with ``answers`` in turn (each a list of replies, made
    from the query's nonce)."""

    def __init__(self, answers: list[list[Callable[[str], bytes]]]) -> None:
        self.answers = answers
        self.asked = 0

    def get(self, key_expr: str, payload: bytes, timeout: float) -> list[_Reply]:
        self.asked += 1
        return [_Reply(p(payload.decode())) for p in (self.answers.pop(0) if self.answers else [])]


def test_a_worker_whose_token_came_before_its_queryable_is_asked_again() -> None:
    """No answer at all is not a refusal: the worker is asked again, and joins."""
    from swarm_runtime.comm.keys import CoordinatorKeys
    from swarm_runtime.comm.messages import WorkerInfoMsg, encode
    from swarm_runtime.nodes import coordinator as module

    now = [100.0]
    coordinator = Coordinator("retry-test", ZenohOptions(), progress=False, clock=lambda: now[0])
    keys = CoordinatorKeys("retry-test")

    def sealed(nonce: str) -> bytes:
        info = WorkerInfoMsg(worker="w1", nonce=nonce, agents_max=4, host="h", pid=1, kind="compute")
        return coordinator.worker_key("w1").seal(keys.info("w1"), encode(info))

    coordinator.session = _Session([[], [sealed]])  # type: ignore[assignment]
    book = JobBook([Job("j0", 3, kind="compute")], clock=lambda: 0.0)
    coordinator.on_worker(keys.worker("w1"), True, book)
    assert coordinator.workers == {} and coordinator.counters.as_dict()["worker_info_unanswered"] == 1
    coordinator.retry_registrations(book)  # not yet: its time has not come
    assert coordinator.session.asked == 1  # type: ignore[attr-defined]
    now[0] += module.INFO_RETRY_S
    coordinator.retry_registrations(book)
    assert coordinator.workers == {"w1": 4} and coordinator.worker_kinds == {"w1": "compute"}
    assert [(w, j.id) for w, j, _ in book.assignments()] == [("w1", "j0")]
    coordinator.retry_registrations(book)
    assert coordinator.session.asked == 2  # type: ignore[attr-defined]  # joined: not asked again
    # a token that goes while its worker is unanswered is not asked again
    coordinator.session = _Session([[]])  # type: ignore[assignment]
    coordinator.on_worker(keys.worker("w2"), True, book)
    coordinator.on_worker(keys.worker("w2"), False, book)
    now[0] += module.INFO_RETRY_S
    coordinator.retry_registrations(book)
    assert coordinator.session.asked == 1  # type: ignore[attr-defined]
