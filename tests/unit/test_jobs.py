"""The coordinator's job bookkeeping: assignment, loss, timeout, duplicates, failures."""

from __future__ import annotations

import pytest

from swarm_runtime.train.jobs import Job, JobBook, JobsFailed


class Clock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def book(teams: list[int], timeout: float = 10.0, clock: Clock | None = None) -> JobBook:
    return JobBook(
        [Job(f"j{i}", t) for i, t in enumerate(teams)], job_timeout_s=timeout, clock=clock or Clock()
    )


def test_free_workers_get_fitting_jobs_one_at_a_time() -> None:
    jobs = book([10, 4, 4])
    jobs.worker_up("small", agents_max=4)
    jobs.worker_up("big", agents_max=10)
    first = jobs.assignments()
    # sorted by worker name: "big" takes the first job, "small" the first one that fits it
    assert [(w, j.id, a) for w, j, a in first] == [("big", "j0", 0), ("small", "j1", 0)]
    assert jobs.assignments() == []  # both busy
    assert jobs.result("small", "j1", 0)
    assert [(w, j.id) for w, j, _ in jobs.assignments()] == [("small", "j2")]


def test_a_team_larger_than_every_worker_waits_and_is_reported() -> None:
    jobs = book([12])
    jobs.worker_up("w", agents_max=10)
    assert jobs.assignments() == []
    assert jobs.unrunnable() == ["j0"]
    jobs.worker_up("w2", agents_max=12)
    assert jobs.unrunnable() == []
    assert [w for w, _, _ in jobs.assignments()] == ["w2"]


def test_a_lost_workers_job_goes_first_to_another_with_a_new_attempt() -> None:
    jobs = book([4, 4])
    jobs.worker_up("a", 4)
    ((_, job, attempt),) = jobs.assignments()
    assert (job.id, attempt) == ("j0", 0)
    jobs.worker_down("a")
    assert list(jobs.queue) == ["j0", "j1"] and jobs.counts["workers_lost"] == 1
    jobs.worker_up("b", 4)
    ((_, job, attempt),) = jobs.assignments()
    assert (job.id, attempt) == ("j0", 1)
    # the lost worker's late result (it was partitioned, not dead) is still the job's first: kept once
    assert jobs.result("a", "j0", 0)
    assert not jobs.result("b", "j0", 1)
    assert jobs.counts["results_duplicate"] == 1
    assert jobs.done == {"j0"}


def test_a_timed_out_job_runs_elsewhere_and_the_first_result_wins() -> None:
    clock = Clock()
    jobs = book([4], timeout=10.0, clock=clock)
    jobs.worker_up("slow", 4)
    jobs.worker_up("zfast", 4)
    assert [w for w, _, _ in jobs.assignments()] == ["slow"]
    clock.now = 9.9
    assert jobs.expire() == []  # the boundary: not yet
    clock.now = 10.0
    assert jobs.expire() == ["j0"]
    assert jobs.expire() == []  # once per timeout period
    ((worker, job, attempt),) = jobs.assignments()
    assert (worker, job.id, attempt) == ("zfast", "j0", 1)
    assert jobs.result("zfast", "j0", 1) and jobs.complete
    assert not jobs.result("slow", "j0", 0)  # the first attempt finishing late is discarded
    assert jobs.busy == 0  # and its worker is free again


def test_losing_a_worker_does_not_requeue_a_job_another_worker_runs() -> None:
    clock = Clock()
    jobs = book([4], timeout=1.0, clock=clock)
    jobs.worker_up("a", 4)
    jobs.assignments()
    clock.now = 2.0
    jobs.expire()
    jobs.worker_up("b", 4)
    jobs.assignments()  # b runs attempt 1
    jobs.worker_down("a")
    assert list(jobs.queue) == []  # not a third copy


def test_results_never_handed_out_or_unknown_are_refused() -> None:
    jobs = book([4])
    jobs.worker_up("a", 4)
    assert not jobs.result("a", "j0", 0)  # not assigned yet: a forged result
    assert not jobs.result("a", "nope", 0)
    assert jobs.counts["results_not_holder"] == 1 and jobs.counts["results_unknown"] == 1
    assert not jobs.done


def test_a_result_or_failure_counts_only_from_the_worker_its_attempt_was_handed_to() -> None:
    clock = Clock()
    jobs = book([4], timeout=1.0, clock=clock)
    jobs.worker_up("a", 4)
    jobs.worker_up("b", 4)
    assert [(w, j.id, n) for w, j, n in jobs.assignments()] == [("a", "j0", 0)]
    # b eavesdropped the job; "nobody" never registered: neither's result or failure counts
    assert not jobs.result("b", "j0", 0) and not jobs.result("nobody", "j0", 0)
    jobs.failed("b", "j0", 0, "forged")
    jobs.failed("nobody", "j0", 0, "forged")
    assert jobs.counts["results_not_holder"] == 2 and jobs.counts["failures_not_holder"] == 2
    assert jobs.jobs["j0"].failures == [] and jobs.busy == 1 and not jobs.done
    clock.now = 1.0
    jobs.expire()
    assert [(w, j.id, n) for w, j, n in jobs.assignments()] == [("b", "j0", 1)]
    assert not jobs.result("a", "j0", 1)  # a holds attempt 0, not 1
    assert jobs.result("a", "j0", 0)  # its own, late: the first result, kept
    assert jobs.done == {"j0"}


def test_failures_requeue_until_the_limit_then_the_round_fails() -> None:
    jobs = JobBook([Job("j0", 4)], max_failures=2)
    jobs.worker_up("a", 4)
    jobs.assignments()
    jobs.failed("a", "j0", 0, "agent refused the model")
    assert list(jobs.queue) == ["j0"] and jobs.busy == 0
    jobs.assignments()
    with pytest.raises(JobsFailed, match=r"failed 2 times.*refused"):
        jobs.failed("a", "j0", 1, "agent refused the model")


def test_a_late_result_of_a_timed_out_job_still_queued_completes_it_and_leaves_the_queue() -> None:
    clock = Clock()
    jobs = book([4, 4], timeout=1.0, clock=clock)
    jobs.worker_up("a", 4)
    jobs.assignments()  # a runs j0; j1 waits
    clock.now = 1.0
    assert jobs.expire() == ["j0"] and list(jobs.queue) == ["j1", "j0"]
    assert jobs.result("a", "j0", 0)  # the slow first attempt arrives before anyone reran it
    assert list(jobs.queue) == ["j1"]  # so it is not handed out again
    assert [j.id for _, j, _ in jobs.assignments()] == ["j1"]


def test_a_job_queued_again_by_a_timeout_is_not_queued_twice_when_its_worker_is_lost() -> None:
    clock = Clock()
    jobs = book([4], timeout=1.0, clock=clock)
    jobs.worker_up("a", 4)
    jobs.assignments()
    clock.now = 1.0
    jobs.expire()
    jobs.worker_down("a")
    assert list(jobs.queue) == ["j0"]


def test_news_of_an_unknown_worker_or_a_finished_job_changes_nothing() -> None:
    jobs = book([4])
    jobs.worker_down("ghost")  # a liveliness drop for a worker never registered
    assert jobs.counts["workers_lost"] == 0
    jobs.worker_up("a", 4)
    jobs.assignments()
    assert jobs.result("a", "j0", 0)
    jobs.failed("a", "j0", 0, "a failure reported after the result")
    jobs.failed("a", "nope", 0, "a job that is not this round's")
    assert list(jobs.queue) == [] and jobs.jobs["j0"].failures == [] and jobs.counts["jobs_failed"] == 0


def test_each_attempt_records_when_it_was_handed_out() -> None:
    clock = Clock()
    jobs = book([4], timeout=10.0, clock=clock)
    jobs.worker_up("a", agents_max=4)
    clock.now = 2.0
    jobs.assignments()
    jobs.worker_up("b", agents_max=4)
    clock.now = 13.0  # past the timeout: queued again, and handed to b
    assert jobs.expire() == ["j0"]
    clock.now = 14.0
    assert [(w, a) for w, _, a in jobs.assignments()] == [("b", 1)]
    assert jobs.jobs["j0"].handed_at == {0: 2.0, 1: 14.0}
