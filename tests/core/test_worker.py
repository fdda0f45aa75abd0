"""core.tetmesh.Worker: one interpreter for many calls; a crash, timeout or cancel ends only that call."""
import os
import threading
import time

import numpy as np
import pytest

from core.errors import SinewError
from core.tetmesh import Worker, call_in_subprocess


def _pid_and_sum(x):
    return os.getpid(), float(np.sum(x))


def _crash():
    os.kill(os.getpid(), 9)


def _sleep():
    time.sleep(60)


def _alive(pid):
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def test_a_worker_runs_many_calls_in_one_process_and_ends_on_close():
    with Worker() as worker:
        pid, total = call_in_subprocess(_pid_and_sum, worker=worker, x=np.arange(4))
        again, total2 = call_in_subprocess(_pid_and_sum, worker=worker, x=np.ones(3))
        assert (total, total2) == (6.0, 3.0)
        assert again == pid != os.getpid()
        assert call_in_subprocess(_pid_and_sum, x=np.ones(1))[0] not in (pid, os.getpid())  # one-shot
        assert _alive(pid)
    assert not _alive(pid)  # close() waits for it to end


def test_after_a_crash_or_cancel_the_next_call_gets_a_new_process():
    with Worker() as worker:
        first, _ = worker.call(_pid_and_sum, x=np.ones(2))
        with pytest.raises(SinewError, match=r"object 'm', stage tetmesh: worker process crashed \(SIGKILL\)"):
            worker.call(_crash, name="m")
        second, _ = worker.call(_pid_and_sum, x=np.ones(2))
        assert second != first
        cancel = threading.Event()
        threading.Timer(0.3, cancel.set).start()
        started = time.perf_counter()
        with pytest.raises(SinewError, match="cancelled"):
            worker.call(_sleep, cancel=cancel, name="m")
        assert time.perf_counter() - started < 10 and not _alive(second)
        with pytest.raises(SinewError, match="cancelled"):  # a set event: nothing is started
            worker.call(_pid_and_sum, cancel=cancel, x=np.ones(1))
        third, total = worker.call(_pid_and_sum, x=np.arange(3))
        assert third not in (first, second) and total == 3.0
