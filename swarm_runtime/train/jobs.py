"""The coordinator's bookkeeping, without a network: which job goes to which worker, and when again.

:class:`JobBook` holds one DAgger round's jobs (one episode each) and the workers that can
run them. Rules, each unit-tested (``tests/unit/test_jobs.py``):

- a free worker gets the first queued job of its kind (a swarm's episode, or a computation)
  whose team fits its ``agents_max``; one job per worker at a time;
- a worker that goes away (its liveliness token is gone) gives its job back to the front of
  the queue, with the attempt number raised;
- a job held longer than ``job_timeout_s`` is queued again for another worker (its first
  worker stays busy until it answers: it is still running an episode);
- a result or a failure counts only from the worker that attempt was handed to (anyone else's,
  for a job it eavesdropped or never had, is counted and ignored);
- the first valid result of a job is kept; every later one (a timed-out attempt finishing,
  a duplicate) is counted and discarded, so nothing is counted twice;
- a job that failed ``max_failures`` times (on any workers) makes the round fail, with the
  reasons: it would fail everywhere (a model the agents refuse, a team no worker can take).
"""

from __future__ import annotations

import time
from collections import Counter, deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field


@dataclass
class Job:
    """One episode to run: ``team`` agents; ``attempts`` counts how often it was handed out."""

    id: str
    team: int
    kind: str = "swarm"
    """Who can run it: ``swarm`` (a sim and its agents) or ``compute`` (a computation only)."""
    attempts: int = 0
    failures: list[str] = field(default_factory=list)
    holders: dict[int, str] = field(default_factory=dict)
    """Attempt → the worker it was handed to."""
    handed_at: dict[int, float] = field(default_factory=dict)
    """Attempt → when it was handed out (the book's clock): a job's time from hand-out to result."""


@dataclass
class _Worker:
    agents_max: int
    kind: str = "swarm"
    job: str | None = None
    attempt: int = -1
    since: float = 0.0


class JobsFailed(RuntimeError):
    """A job failed on ``max_failures`` attempts."""


class JobBook:
    """Assignment, re-assignment and de-duplication of one round's jobs; ``clock`` is injected."""

    def __init__(
        self,
        jobs: Iterable[Job],
        job_timeout_s: float = 600.0,
        max_failures: int = 3,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.jobs = {job.id: job for job in jobs}
        self.queue: deque[str] = deque(self.jobs)
        self.done: set[str] = set()
        self.workers: dict[str, _Worker] = {}
        self.job_timeout_s = job_timeout_s
        self.max_failures = max_failures
        self.clock = clock
        self.counts: Counter[str] = Counter()

    # ------------------------------------------------------------------ workers
    def worker_up(self, worker: str, agents_max: int, kind: str = "swarm") -> None:
        """A worker registered (or came back): it can take jobs of its ``kind``."""
        if worker not in self.workers:
            self.workers[worker] = _Worker(agents_max, kind)
            self.counts["workers_joined"] += 1

    def worker_down(self, worker: str) -> None:
        """A worker went away: its job, if it held one, is queued again first."""
        state = self.workers.pop(worker, None)
        if state is None:
            return
        self.counts["workers_lost"] += 1
        if state.job is not None and not self._held_by_others(state.job, None):
            self._requeue(state.job, front=True)

    @property
    def alive(self) -> int:
        return len(self.workers)

    @property
    def busy(self) -> int:
        return sum(w.job is not None for w in self.workers.values())

    # ------------------------------------------------------------------ jobs
    def _held_by_others(self, job_id: str, worker: str | None) -> bool:
        return any(w.job == job_id for name, w in self.workers.items() if name != worker)

    def _requeue(self, job_id: str, front: bool = False) -> None:
        if job_id in self.done or job_id in self.queue:
            return
        self.counts["jobs_requeued"] += 1
        (self.queue.appendleft if front else self.queue.append)(job_id)

    def assignments(self) -> list[tuple[str, Job, int]]:
        """(worker, job, attempt) for every free worker that a queued job fits; marks them busy."""
        out = []
        for name in sorted(self.workers):
            state = self.workers[name]
            if state.job is not None:
                continue
            fitting = next((j for j in self.queue if self._fits(self.jobs[j], state)), None)
            if fitting is None:
                continue
            self.queue.remove(fitting)
            job = self.jobs[fitting]
            attempt = job.attempts
            job.attempts += 1
            job.holders[attempt] = name
            job.handed_at[attempt] = self.clock()
            state.job, state.attempt, state.since = fitting, attempt, self.clock()
            out.append((name, job, attempt))
        return out

    @staticmethod
    def _fits(job: Job, worker: _Worker) -> bool:
        return job.kind == worker.kind and job.team <= worker.agents_max

    def holds(self, worker: str, job_id: str, attempt: int) -> bool:
        """Whether attempt ``attempt`` of ``job_id`` was handed to ``worker``."""
        job = self.jobs.get(job_id)
        return job is not None and job.holders.get(attempt) == worker

    def result(self, worker: str, job_id: str, attempt: int) -> bool:
        """A worker's result for a job arrived; True when it is the job's first and must be kept."""
        if job_id in self.jobs and not self.holds(worker, job_id, attempt):
            self.counts["results_not_holder"] += 1  # an attempt this worker was never given
            return False
        state = self.workers.get(worker)
        if state is not None and (state.job, state.attempt) == (job_id, attempt):
            state.job = None
        if job_id not in self.jobs or job_id in self.done:
            self.counts["results_duplicate" if job_id in self.jobs else "results_unknown"] += 1
            return False
        if attempt >= self.jobs[job_id].attempts:
            self.counts["results_unknown"] += 1  # never handed out: not ours
            return False
        self.done.add(job_id)
        if job_id in self.queue:
            self.queue.remove(job_id)
        return True

    def expects(self, job_id: str) -> bool:
        """Whether ``job_id`` is one of this round's jobs and still without a result."""
        return job_id in self.jobs and job_id not in self.done

    def failed(self, worker: str, job_id: str, attempt: int, reason: str) -> None:
        """A worker could not run a job; it is queued again, or the round fails after too many."""
        if not self.holds(worker, job_id, attempt):
            self.counts["failures_not_holder"] += 1
            return
        state = self.workers.get(worker)
        if state is not None and (state.job, state.attempt) == (job_id, attempt):
            state.job = None
        job = self.jobs.get(job_id)
        if job is None or job_id in self.done:
            return
        job.failures.append(f"{worker}: {reason}")
        self.counts["jobs_failed"] += 1
        if len(job.failures) >= self.max_failures:
            raise JobsFailed(f"job {job_id} failed {len(job.failures)} times; last: {job.failures[-1]}")
        if not self._held_by_others(job_id, worker):
            self._requeue(job_id)

    def expire(self) -> list[str]:
        """Jobs held past ``job_timeout_s``: queued again for another worker; returns their ids."""
        now = self.clock()
        expired = []
        for state in self.workers.values():
            if state.job is None or now - state.since < self.job_timeout_s or state.job in self.done:
                continue
            if state.job not in self.queue:
                expired.append(state.job)
                self.counts["jobs_timed_out"] += 1
                self._requeue(state.job)
            state.since = now  # one re-queue per timeout period, not one per call
        return expired

    def unrunnable(self) -> list[str]:
        """Queued jobs that no registered worker is large enough for, or of the right kind."""
        workers = list(self.workers.values())
        return [j for j in self.queue if not any(self._fits(self.jobs[j], w) for w in workers)]

    @property
    def complete(self) -> bool:
        return len(self.done) == len(self.jobs)
