"""One collector's record in the driver: which stats are taken, how deaths
are counted, and when restarts become a crash loop (deploy/job/ray/collector_record.py)."""

import pytest

from deploy.job.errors import JobError
from deploy.job.ray.collector_record import DEATH_BURST_S, MAX_FUTILE_RESTARTS, CollectorRecord

CHUNK = 100


def stats(pid, steps):
    return {"pid": pid, "env_steps": steps, "episodes": 0}


def test_a_new_process_is_taken_once_it_has_its_old_counters():
    record = CollectorRecord.starting(0, {"env_steps": 500, "episodes": 3})
    assert record.accept(stats(11, 10))["env_steps"] == 500  # not yet given its counters
    assert record.accept(stats(11, 520))["pid"] == 11
    assert record.accept(None)["env_steps"] == 520  # no answer: the last stats stand
    assert record.accept(stats(12, 900))["pid"] == 11  # another process before its death was handled
    record.died(ray_restarts=1, chunk_size=CHUNK, now=0.0, last_error="killed")
    assert record.accept(stats(12, 520))["pid"] == 12


def test_a_crash_loop_is_found_however_fast_it_dies_when_ray_counts_each_death():
    record = CollectorRecord.starting(0, {"env_steps": 0, "episodes": 0})
    for n in range(1, MAX_FUTILE_RESTARTS):  # no process ever reports: every death within a burst
        record.died(ray_restarts=n, chunk_size=CHUNK, now=0.1 * n, last_error="exit 134")
    assert record.restarts == MAX_FUTILE_RESTARTS - 1
    with pytest.raises(JobError, match=rf"^the collector 0 keeps dying: {MAX_FUTILE_RESTARTS} restarts in a row, "):
        record.died(ray_restarts=MAX_FUTILE_RESTARTS, chunk_size=CHUNK, now=1.0, last_error="exit 134")


def test_failed_calls_while_ray_has_not_counted_a_restart_are_one_death():
    """A lost node's calls fail for seconds before Ray declares it dead."""
    record = CollectorRecord.starting(0, {"env_steps": 0, "episodes": 0})
    record.accept(stats(11, 50))
    for t in range(30):
        record.died(ray_restarts=0, chunk_size=CHUNK, now=float(t), last_error="unavailable")
    assert record.futile_restarts == 0 and record.restarts == 1


def test_a_restart_after_a_chunk_of_steps_is_not_futile_and_resets_the_count():
    record = CollectorRecord.starting(0, {"env_steps": 0, "episodes": 0})
    for n in range(1, MAX_FUTILE_RESTARTS):
        record.died(ray_restarts=n, chunk_size=CHUNK, now=float(n), last_error="exit")
    assert record.futile_restarts == MAX_FUTILE_RESTARTS - 1
    record.accept(stats(20, CHUNK))  # a process that delivered a chunk
    record.died(ray_restarts=MAX_FUTILE_RESTARTS, chunk_size=CHUNK, now=9.0, last_error="exit")
    assert record.futile_restarts == 0


def test_without_ray_s_count_failures_within_the_burst_are_one_death_and_later_ones_are_not():
    record = CollectorRecord.starting(0, {"env_steps": 0, "episodes": 0})
    record.died(ray_restarts=None, chunk_size=CHUNK, now=0.0, last_error="exit")
    record.died(ray_restarts=None, chunk_size=CHUNK, now=DEATH_BURST_S / 2, last_error="exit")
    assert record.futile_restarts == 1
    record.died(ray_restarts=None, chunk_size=CHUNK, now=DEATH_BURST_S * 3, last_error="exit")
    assert record.futile_restarts == 2
