"""core.workers.Worker: one interpreter for many calls; a crash, timeout or cancel ends only that call."""

import os
import threading
import time

import numpy as np
import pytest

from core.errors import SinewError
from core.workers import STALE_FOLDER_S, Worker, call_in_subprocess


def _pid_and_sum(x):
    return os.getpid(), float(np.sum(x))


def _crash():
    os.kill(os.getpid(), 9)


def _sleep():
    time.sleep(60)


def _blas_threads():
    return os.environ.get("OPENBLAS_NUM_THREADS"), os.environ.get("MKL_NUM_THREADS")


def _alive(pid):
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def test_a_worker_runs_many_calls_in_one_process_and_ends_on_close():
    with Worker() as worker:
        pid, total = call_in_subprocess(_pid_and_sum, stage="test", worker=worker, x=np.arange(4))
        again, total2 = call_in_subprocess(_pid_and_sum, stage="test", worker=worker, x=np.ones(3))
        assert (total, total2) == (6.0, 3.0)
        assert again == pid != os.getpid()
        assert call_in_subprocess(_pid_and_sum, stage="test", x=np.ones(1))[0] not in (pid, os.getpid())  # one-shot
        assert _alive(pid)
    assert not _alive(pid)  # close() waits for it to end


def test_after_a_crash_or_cancel_the_next_call_gets_a_new_process():
    with Worker() as worker:
        first, _ = worker.call(_pid_and_sum, stage="smooth", x=np.ones(2))
        with pytest.raises(SinewError, match=r"object 'm', stage smooth: worker process crashed \(SIGKILL"):
            worker.call(_crash, stage="smooth", name="m")
        second, _ = worker.call(_pid_and_sum, stage="smooth", x=np.ones(2))
        assert second != first
        cancel = threading.Event()
        threading.Timer(0.3, cancel.set).start()
        started = time.perf_counter()
        with pytest.raises(SinewError, match="cancelled"):
            worker.call(_sleep, stage="smooth", cancel=cancel, name="m")
        assert time.perf_counter() - started < 10 and not _alive(second)
        with pytest.raises(SinewError, match="cancelled"):  # a set event: nothing is started
            worker.call(_pid_and_sum, stage="smooth", cancel=cancel, x=np.ones(1))
        third, total = worker.call(_pid_and_sum, stage="smooth", x=np.arange(3))
        assert third not in (first, second) and total == 3.0


def _allocate(megabytes):
    block = np.ones(int(megabytes * 2**20 // 8))
    return float(block[-1])


def test_memory_limit_fails_the_call_not_the_machine():
    with Worker() as worker:
        with pytest.raises(
            SinewError,
            match=r"object 'big', stage tetmesh: ran out of memory while allocating: more "
            r"than the worker's limit of 1500 MB \(parameter worker_memory_limit\)",
        ):
            worker.call(
                _allocate, stage="tetmesh", name="big", memory_limit_mb=1500, doing="allocating", megabytes=4000
            )
        pid = worker.pid
        # the same process goes on, and a call without a limit may use more than the last one's
        assert worker.call(_allocate, stage="tetmesh", megabytes=1600) == 1.0
        assert worker.pid == pid


def test_a_signal_names_the_signal_what_was_done_and_the_memory():
    with pytest.raises(SinewError) as err:
        call_in_subprocess(
            _crash, stage="overlaps", name="m", doing="subtracting 2 later objects", memory_limit_mb=2000
        )
    text = str(err.value)
    assert text.startswith("object 'm', stage overlaps: worker process crashed (SIGKILL: killed from outside")
    assert "while subtracting 2 later objects; its peak memory was" in text and "(limit 2000 MB" in text


def test_time_limit_names_the_parameter():
    started = time.perf_counter()
    with pytest.raises(
        SinewError,
        match=r"^object 'm', stage smooth: stopped after 0.5 s while smoothing: the time "
        r"limit per object \(parameter worker_time_limit\)$",
    ):
        call_in_subprocess(_sleep, stage="smooth", name="m", timeout=0.5, doing="smoothing")
    assert time.perf_counter() - started < 10


_ORPHAN_PARENT = """
import sys, time
sys.path.insert(0, sys.argv[1])
from core.workers import Worker
from tests.core.test_worker import _pid_and_sum, _sleep
worker = Worker()
worker._start()
if sys.argv[2] == "idle":  # between two calls, waiting for the next request
    worker.call(_pid_and_sum, stage="smooth", x=[1.0])
print(worker.pid, worker.folder, flush=True)
worker.call(_sleep, stage="tetmesh") if sys.argv[2] == "busy" else time.sleep(60)
"""


@pytest.mark.parametrize("state", ["busy", "idle"])
def test_a_worker_whose_parent_was_killed_exits_and_removes_its_folder(state):
    """Busy: its watch thread notices. Idle: its requests end as the parent dies, before the
    worker is anyone else's child (the kernel closes the pipe first), and it must still go."""
    import signal
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    parent = subprocess.Popen(
        [sys.executable, "-c", _ORPHAN_PARENT, str(root), state], stdout=subprocess.PIPE, text=True, cwd=root
    )
    pid, folder = parent.stdout.readline().split()
    pid = int(pid)
    time.sleep(1.0)  # the worker is in its call
    assert _alive(pid) and Path(folder).is_dir()
    parent.send_signal(signal.SIGKILL)
    parent.wait()
    deadline = time.monotonic() + 10
    while (_alive(pid) or Path(folder).exists()) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not Path(folder).exists()
    assert not _alive(pid) or Path(f"/proc/{pid}/stat").read_text().split(")")[1].split()[0] == "Z"


def test_folders_of_workers_killed_with_their_parent_go_when_the_next_worker_starts():
    """``kill -9`` of the process group: nothing of the run is left to clean up, so a worker
    started (by any run) later removes the folders whose parent is gone, and only those."""
    import signal
    import subprocess
    import sys
    import tempfile
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    parent = subprocess.Popen(
        [sys.executable, "-c", _ORPHAN_PARENT, str(root), "busy"],
        stdout=subprocess.PIPE,
        text=True,
        cwd=root,
        start_new_session=True,
    )
    pid, folder = parent.stdout.readline().split()
    time.sleep(1.0)  # the worker is in its call
    os.killpg(parent.pid, signal.SIGKILL)
    parent.wait()
    deadline = time.monotonic() + 10
    while _alive(int(pid)) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert Path(folder).is_dir()  # nobody was left to remove it
    with Worker() as live:
        live.call(_pid_and_sum, stage="smooth", x=[1.0])
        assert Path(folder).is_dir()  # touched just now: its parent may live in another PID namespace
    stale = time.time() - STALE_FOLDER_S - 1
    os.utime(folder, (stale, stale))
    with Worker() as live:
        live.call(_pid_and_sum, stage="smooth", x=[1.0])
        assert not Path(folder).exists()
        assert Path(live.folder).is_dir() and Path(live.folder).name.startswith(f"sinew_worker_{os.getpid()}_")
        os.utime(live.folder, (stale, stale))
        with Worker() as other:  # a live parent's folders stay
            other.call(_pid_and_sum, stage="smooth", x=[1.0])
            assert Path(live.folder).is_dir()
    assert Path(folder).parent == Path(tempfile.gettempdir())


def _native_bad_alloc():
    raise RuntimeError("std::bad_alloc")  # what gmsh's and CGAL's bindings raise when malloc fails


def test_a_native_allocation_failure_is_named_as_memory():
    with pytest.raises(
        SinewError,
        match=r"^object 'm', stage tetmesh: ran out of memory while meshing: more than "
        r"the worker's limit of 1000 MB \(parameter worker_memory_limit\)$",
    ):
        call_in_subprocess(_native_bad_alloc, stage="tetmesh", name="m", memory_limit_mb=1000, doing="meshing")


def test_progress_reaches_the_caller_from_the_worker():
    """A call with ``progress`` gets the fractions the function reports in the worker process,
    increasing, while it runs (not only at the end), and its file is gone afterwards."""
    from conftest import subdivided_surface

    from core.smooth import taubin_smooth

    # 1.8 M triangles: seconds (at 455k a fast machine's 3.13 run reported 4 fractions, not 5)
    v, f = subdivided_surface("soleus_l", 3)
    heard = []
    with Worker() as worker:
        out, result = call_in_subprocess(
            taubin_smooth,
            stage="smooth",
            worker=worker,
            progress=lambda x: heard.append((time.perf_counter(), x)),
            vertices=v,
            faces=f,
        )
        assert not [p for p in os.listdir(worker.folder) if p.startswith("progress")]
    ended = time.perf_counter()
    fractions = [x for _, x in heard]
    assert len(fractions) >= 5 and fractions == sorted(fractions) and 0 < fractions[0] < 0.5
    assert ended - heard[0][0] > 1.0  # heard while it ran
    assert out.shape == v.shape and result.faces == len(f)


def test_workers_run_one_blas_thread_each_unless_the_environment_says_otherwise(monkeypatch):
    """The workers are the parallelism: OpenBLAS's own second thread would spin on another
    worker's core (the leg's FE fibres: 10.1 CPU s in 5.6 s with it, 4.4 in 4.4 s without)."""
    monkeypatch.delenv("OPENBLAS_NUM_THREADS", raising=False)
    monkeypatch.delenv("MKL_NUM_THREADS", raising=False)
    assert call_in_subprocess(_blas_threads, stage="test") == ("1", "1")
    monkeypatch.setenv("OPENBLAS_NUM_THREADS", "2")  # a user's own choice is kept
    assert call_in_subprocess(_blas_threads, stage="test") == ("2", "1")


def test_queued_jobs_run_once_each_and_an_idle_worker_takes_from_the_longest_queue():
    """``run_queued``: each worker its own queue first, then the smallest (last) item of the longest
    other queue; a failing call stops the rest and is raised."""
    from core.workers import run_queued

    workers = [Worker(), Worker()]
    try:
        ran = []

        def call(k, worker):
            ran.append((k, workers.index(worker)))
            return call_in_subprocess(os.getpid, stage="test", worker=worker)

        done = run_queued(workers, [[0, 1, 2, 3, 4, 5], []], call, threading.Event())
        assert sorted(done) == list(range(6)) and sorted(k for k, _ in ran) == list(range(6))
        assert {w for _, w in ran} == {0, 1}  # the second worker took from the first one's queue
        first_of_second = next(k for k, w in ran if w == 1)
        assert first_of_second == 5  # the smallest: the first worker keeps its biggest
        pids = {w: done[k] for k, w in ran}
        assert pids[0] != pids[1]  # each call in its own worker's process

        stop, started = threading.Event(), []

        def failing(k, worker):
            started.append(k)
            if k == 0:
                raise ValueError("job 0 failed")
            return k

        with pytest.raises(ValueError, match="job 0 failed"):
            run_queued(workers[:1], [[0, 1, 2]], failing, stop)
        assert stop.is_set() and started == [0]
    finally:
        for worker in workers:
            worker.close()
