"""The job state machine, driven by hand: no cluster, no clock, no store."""
import random

import pytest

from pointmill.service.machine import (Abort, Cancel, CancelChunks, ChunkDone, ChunkFailed, ChunkState, FinishJob, Halt,
                             JobMachine, JobState, MarkChunk, RequestTasks, Resize, Retry, RetryPolicy, Shutdown,
                             Start, Submit, TasksFed, Tick)


def of(actions, kind):
    return [a for a in actions if isinstance(a, kind)]


def feed(m, keys, now=0.0, exhausted=True, skipped=0):
    return m.handle(TasksFed(now, tuple(keys), skipped, exhausted))


def test_start_requests_a_window_of_tasks_and_submits_them():
    m = JobMachine(window=3)
    out = m.handle(Start(0.0))
    assert out == [RequestTasks(3)]
    assert m.state is JobState.RUNNING
    out = feed(m, ["a", "b", "c"], exhausted=False)
    assert of(out, Submit) == [Submit("a", 1), Submit("b", 1), Submit("c", 1)]
    assert of(out, RequestTasks) == []  # window full
    assert m.in_flight == {"a", "b", "c"}


def test_in_flight_never_exceeds_window_and_stream_is_pulled_lazily():
    rng = random.Random(3)
    m = JobMachine(window=4)
    source = [f"k{i}" for i in range(50)]
    pos = 0
    pulled_max = 0
    out = m.handle(Start(0.0))
    done = set()
    t = 0.0
    while not m.finished:
        reqs = of(out, RequestTasks)
        out = [a for a in out if not isinstance(a, RequestTasks)]
        for r in reqs:
            chunk = source[pos:pos + r.n]
            pos += len(chunk)
            pulled_max = max(pulled_max, pos - len(done))
            out += feed(m, chunk, exhausted=pos >= len(source))
        assert len(m.in_flight) <= 4
        if m.finished:
            break
        key = rng.choice(sorted(m.in_flight))
        t += 1
        done.add(key)
        out += m.handle(ChunkDone(key, t, points=10))
    assert m.state is JobState.SUCCEEDED
    assert len(done) == 50
    assert pulled_max <= 4  # never more than the window held live
    c = m.counts()
    assert (c.total, c.done, c.points, c.failed) == (50, 50, 500, 0)


def test_retry_with_exponential_backoff_then_success():
    m = JobMachine(window=2, policy=RetryPolicy(max_attempts=3, base_delay=1.0, factor=2.0))
    m.handle(Start(0.0))
    feed(m, ["a"])
    out = m.handle(ChunkFailed("a", 10.0, "OSError: flaky"))
    assert of(out, Retry) == [Retry("a", 2, 11.0, "OSError: flaky")]
    assert m.next_deadline() == 11.0
    assert m.handle(Tick(10.9)) == []  # not yet due
    out = m.handle(Tick(11.0))
    assert out == [Submit("a", 2)]
    out = m.handle(ChunkFailed("a", 20.0, "OSError: again"))
    assert of(out, Retry) == [Retry("a", 3, 22.0, "OSError: again")]  # 2 s after the 2nd failure
    out = m.handle(Tick(22.5))
    assert out == [Submit("a", 3)]
    out = m.handle(ChunkDone("a", 23.0, points=7))
    assert out == [MarkChunk("a", ChunkState.DONE, 3), FinishJob(JobState.SUCCEEDED, None)]
    assert m.counts().retries == 2


def test_backoff_is_capped():
    p = RetryPolicy(max_attempts=10, base_delay=1.0, factor=3.0, max_delay=20.0)
    assert [p.delay(i) for i in range(1, 6)] == [1.0, 3.0, 9.0, 20.0, 20.0]


def test_attempts_exhausted_gives_partial_with_error():
    m = JobMachine(window=2, policy=RetryPolicy(max_attempts=2, base_delay=0.5))
    m.handle(Start(0.0))
    feed(m, ["a", "b"])
    m.handle(ChunkDone("b", 1.0, points=5))
    m.handle(ChunkFailed("a", 1.0, "boom"))
    m.handle(Tick(1.5))
    out = m.handle(ChunkFailed("a", 2.0, "boom again"))
    assert out[0] == MarkChunk("a", ChunkState.FAILED, 2, "boom again")
    assert out[-1] == FinishJob(JobState.PARTIAL, "1 of 2 chunks failed")
    assert m.failures == {"a": "boom again"}


def test_non_retryable_error_fails_at_once():
    m = JobMachine(window=2, policy=RetryPolicy(max_attempts=5))
    m.handle(Start(0.0))
    feed(m, ["a", "b"])
    out = m.handle(ChunkFailed("a", 1.0, "UnreadableFileError: x.laz: bad", retryable=False))
    assert out == [MarkChunk("a", ChunkState.FAILED, 1, "UnreadableFileError: x.laz: bad")]
    assert m.counts().retries == 0


def test_all_failed_is_failed():
    m = JobMachine(window=2, policy=RetryPolicy(max_attempts=1))
    m.handle(Start(0.0))
    feed(m, ["a", "b"])
    m.handle(ChunkFailed("a", 1.0, "x"))
    out = m.handle(ChunkFailed("b", 1.0, "y"))
    assert out[-1] == FinishJob(JobState.FAILED, "all 2 chunks failed")


def test_skipped_chunks_count_as_complete_and_empty_chunks_are_done():
    m = JobMachine(window=4)
    m.handle(Start(0.0))
    out = feed(m, ["c"], skipped=5)
    assert of(out, Submit) == [Submit("c", 1)]
    out = m.handle(ChunkDone("c", 1.0, points=0, empty=True))
    assert out == [MarkChunk("c", ChunkState.EMPTY, 1), FinishJob(JobState.SUCCEEDED, None)]
    c = m.counts()
    assert (c.total, c.skipped, c.empty, c.done, c.complete) == (6, 5, 1, 0, 6)


def test_everything_already_done_succeeds_without_submitting():
    m = JobMachine(window=4)
    m.handle(Start(0.0))
    out = feed(m, [], skipped=36)
    assert of(out, Submit) == []
    assert out[-1] == FinishJob(JobState.SUCCEEDED, None)


def test_empty_job_succeeds():
    m = JobMachine(window=2)
    m.handle(Start(0.0))
    assert feed(m, []) == [FinishJob(JobState.SUCCEEDED, None)]
    assert m.counts().total == 0


def test_due_retry_goes_before_untried_chunks():
    m = JobMachine(window=1, policy=RetryPolicy(base_delay=1.0))
    m.handle(Start(0.0))
    feed(m, ["a", "b", "c"])
    out = m.handle(ChunkFailed("a", 0.0, "e"))
    assert of(out, Submit) == [Submit("b", 1)]  # a waits, b takes the slot
    m.handle(Tick(5.0))  # a is due but the window is full
    out = m.handle(ChunkDone("b", 5.0))
    assert of(out, Submit) == [Submit("a", 2)]  # retry first, c after
    out = m.handle(ChunkDone("a", 6.0))
    assert of(out, Submit) == [Submit("c", 1)]


def test_cancel_cancels_in_flight_and_waiting_and_stops_submitting():
    m = JobMachine(window=2, policy=RetryPolicy(base_delay=10.0))
    m.handle(Start(0.0))
    feed(m, ["a", "b", "c", "d"], exhausted=False)
    m.handle(ChunkDone("a", 1.0))  # c submitted
    m.handle(ChunkFailed("b", 1.0, "e"))  # b waits, d submitted
    assert m.in_flight == {"c", "d"}
    out = m.handle(Cancel(2.0, "user"))
    assert out == [CancelChunks(("c", "d")), MarkChunk("c", ChunkState.CANCELLED, 1),
                   MarkChunk("d", ChunkState.CANCELLED, 1), MarkChunk("b", ChunkState.CANCELLED, 1),
                   FinishJob(JobState.CANCELLED, "user")]
    assert m.state is JobState.CANCELLED
    # late events after the end are ignored
    assert m.handle(ChunkDone("c", 3.0)) == []
    assert m.handle(Tick(100.0)) == []


def test_shutdown_halts_without_final_state():
    m = JobMachine(window=2)
    m.handle(Start(0.0))
    feed(m, ["a", "b", "c"])
    m.handle(ChunkDone("a", 1.0))
    out = m.handle(Shutdown(2.0))
    assert out == [CancelChunks(("b", "c")), MarkChunk("b", ChunkState.PENDING, 1),
                   MarkChunk("c", ChunkState.PENDING, 1), Halt()]
    assert m.finished and m.state is JobState.RUNNING


def test_abort_fails_the_job():
    m = JobMachine(window=2)
    m.handle(Start(0.0))
    feed(m, ["a"], exhausted=False)
    out = m.handle(Abort(1.0, "cluster lost"))
    assert out[0] == CancelChunks(("a",))
    assert out[-1] == FinishJob(JobState.FAILED, "cluster lost")


def test_max_failed_aborts_early():
    m = JobMachine(window=3, policy=RetryPolicy(max_attempts=1, max_failed=2))
    m.handle(Start(0.0))
    feed(m, ["a", "b", "c"], exhausted=False)
    m.handle(ChunkFailed("a", 1.0, "x"))
    out = m.handle(ChunkFailed("b", 1.0, "y"))
    assert out[-1].state is JobState.FAILED and "2 chunks failed" in out[-1].error
    assert CancelChunks(("c",)) in out


def test_resize_grows_the_window():
    m = JobMachine(window=1)
    m.handle(Start(0.0))
    feed(m, ["a", "b", "c"])
    out = m.handle(Resize(1.0, 3))
    assert of(out, Submit) == [Submit("b", 1), Submit("c", 1)]


def test_unknown_or_duplicate_events():
    m = JobMachine(window=2)
    m.handle(Start(0.0))
    feed(m, ["a"], exhausted=False)
    assert m.handle(ChunkDone("zzz", 1.0)) == []
    with pytest.raises(ValueError, match="fed twice"):
        feed(m, ["a"])
    with pytest.raises(ValueError):
        JobMachine(window=0)
    with pytest.raises(ValueError):
        RetryPolicy(max_attempts=0)


def test_random_failure_storm_every_chunk_accounted_once():
    """Whatever the interleaving, each chunk ends exactly once, attempts never exceed the limit."""
    rng = random.Random(11)
    pol = RetryPolicy(max_attempts=3, base_delay=0.5, factor=2.0)
    m = JobMachine(window=5, policy=pol)
    keys = [f"k{i}" for i in range(200)]
    pos = 0
    t = 0.0
    ended: dict[str, ChunkState] = {}
    attempts: dict[str, int] = {}
    queue = m.handle(Start(t))
    while queue or not m.finished:
        while queue:
            a = queue.pop(0)
            if isinstance(a, RequestTasks):
                chunk = keys[pos:pos + a.n]
                pos += len(chunk)
                queue += feed(m, chunk, t, exhausted=pos >= len(keys))
            elif isinstance(a, Submit):
                attempts[a.key] = a.attempt
                assert a.attempt <= pol.max_attempts
            elif isinstance(a, MarkChunk):
                assert a.key not in ended
                ended[a.key] = a.state
        if m.finished:
            break
        t += 0.3
        if m.in_flight:
            k = rng.choice(sorted(m.in_flight))
            if rng.random() < 0.35:
                queue += m.handle(ChunkFailed(k, t, "flaky", retryable=rng.random() < 0.9))
            else:
                queue += m.handle(ChunkDone(k, t, points=1))
        queue += m.handle(Tick(t))
    assert set(ended) == set(keys)
    c = m.counts()
    assert c.done + c.failed == 200
    assert c.done == sum(s is ChunkState.DONE for s in ended.values())
    assert m.state is (JobState.PARTIAL if c.failed else JobState.SUCCEEDED)


def test_data_warnings_end_succeeded_with_warnings_never_plain_succeeded():
    # a chunk that left points of a file out: every tile written, but not plainly "succeeded"
    m = JobMachine(window=2)
    m.handle(Start(0.0))
    feed(m, ["a", "b"])
    m.handle(ChunkDone("a", 1.0, points=5))
    out = m.handle(ChunkDone("b", 2.0, points=5, warnings=1))
    assert of(out, FinishJob) == [FinishJob(JobState.SUCCEEDED_WITH_WARNINGS, m.error)]
    assert m.state.terminal and m.state.wrote_mosaic and "1 data warning" in m.error
    # files set aside when the job was prepared count from the start, even if no chunk runs
    m = JobMachine(window=2, warnings=3)
    m.handle(Start(0.0))
    out = feed(m, [], skipped=4)
    assert m.state is JobState.SUCCEEDED_WITH_WARNINGS and "3 data warning" in m.error
    # a failed chunk still makes it partial: failures outrank warnings
    m = JobMachine(window=2, policy=RetryPolicy(max_attempts=1), warnings=1)
    m.handle(Start(0.0))
    feed(m, ["a", "b"])
    m.handle(ChunkDone("a", 1.0))
    m.handle(ChunkFailed("b", 2.0, "boom"))
    assert m.state is JobState.PARTIAL
    # and without any warning it is plain succeeded
    m = JobMachine(window=1)
    m.handle(Start(0.0))
    feed(m, ["a"])
    m.handle(ChunkDone("a", 1.0, warnings=0))
    assert m.state is JobState.SUCCEEDED and m.error is None


def test_exit_codes_by_state():
    from pointmill.service.report import exit_code

    assert [exit_code(s) for s in JobState] == [1, 1, 0, 3, 1, 1, 1]
    assert exit_code("succeeded_with_warnings") == 3 and exit_code("nonsense") == 1
