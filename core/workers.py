"""Worker processes: every stage's native code (manifold3d, gmsh, fTetWild, CGAL, numpy on big
meshes) runs in another Python interpreter, so a crash, a hang or a runaway allocation ends one
object's stage with a :class:`SinewError`, never the caller (Blender) or the machine.

:func:`call_in_subprocess` runs one call, in a fresh interpreter or in a :class:`Worker` kept for
several objects (start-up: 0.2-0.3 s, more than smoothing a small muscle). Per call:

- ``timeout`` (seconds, the parameter ``worker_time_limit``): the worker is killed and the
  object fails with a line naming the limit and the parameter to raise;
- ``memory_limit_mb`` (``worker_memory_limit``): the worker's address space is capped
  (``RLIMIT_AS``, where the platform has it and accepts the value: Linux; not Windows), so an
  allocation beyond it fails inside the worker
  (a MemoryError, or a native abort) instead of growing until the kernel kills something;
- a worker that dies by a signal is named with the signal, what it was doing and its peak memory;
- ``cancel`` (a ``threading.Event``): killed at once (Esc in Blender, Ctrl-C in the batch).

A worker whose parent died (``kill -9``) notices within :data:`PARENT_POLL_S` seconds, removes
its ``sinew_worker_<parent pid>_*`` folder and exits; the folders of workers killed with their
parent (``kill -9`` of the process group) go when a worker starts :data:`STALE_FOLDER_S` later.
"""

import contextlib
import os
import pickle
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path

from .errors import SinewError

#: signals by which native code ends its own process (a fault of the library, not a limit or a kill
#: from outside): the caller may try another library on the same input
NATIVE_CRASH_SIGNALS = ("SIGSEGV", "SIGBUS", "SIGABRT", "SIGFPE", "SIGILL")
#: tests set this in the environment to make the named native call crash its worker for real
#: (``gmsh``: :func:`core.tetmesh._gmsh_volume` gets SIGSEGV, as gmsh 4.15's HXT does on some
#: thin multi-piece cartilage of scan-like data)
FAULT_VARIABLE = "SINEW_FAULT"


class WorkerCrash(SinewError):
    """The worker died by ``signal_name`` (one of :data:`NATIVE_CRASH_SIGNALS`) in native code."""

    def __init__(self, message, *, signal_name, obj=None, stage=None):
        super().__init__(message, obj=obj, stage=stage)
        self.signal_name = signal_name


def crash_here_if_injected(where: str) -> None:
    """Crash this process with SIGSEGV when the environment asks for a fault at ``where``."""
    if os.environ.get(FAULT_VARIABLE) == where:
        os.kill(os.getpid(), signal.SIGSEGV)


TIME_LIMIT_PARAMETER = "worker_time_limit"
MEMORY_LIMIT_PARAMETER = "worker_memory_limit"
PARENT_POLL_S = 0.5
#: how often a call's progress is written by the worker and read by the parent (seconds)
PROGRESS_EVERY_S = 0.2
FOLDER_PREFIX = "sinew_worker_"
#: one BLAS thread per worker (unless the environment says otherwise): the workers are the
#: parallelism, one per core, and OpenBLAS's second thread spins while it waits, on the core
#: another worker needs. The FE fibres of the whole leg: 10.1 CPU s in 5.6 s with it, 4.4 CPU s
#: in 4.4 s without; smoothing the leg's 63 surfaces in one process 7.4 CPU s against 4.0, the
#: same time
WORKER_ENVIRONMENT = {"OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
#: a worker folder whose parent is gone is removed once untouched this long (seconds): a process
#: in another PID namespace sharing /tmp (a container) looks gone from here
STALE_FOLDER_S = 600.0

# The worker gets the caller's sys.path (site-packages, Blender's extension wheels) and registers
# this package under the caller's name for it (``core``, ``sinew.core``, ``bl_ext.<repo>.sinew.core``:
# the packages above it as empty namespaces), so functions and the results they return (dataclasses
# of core) are the same classes on both sides of the pipe. It runs one call per line "N" on stdin
# (in<N>.pkl -> out<N>.pkl) until stdin closes; a call that reports progress gets a ``progress``
# argument writing its fraction done to progress<N>. A thread watches the parent: once it is gone (its
# pid is no longer our parent), the folder goes too; and at the end of requests.
_BOOTSTRAP = """
import importlib, importlib.util, os, pickle, shutil, sys, threading, time, types
job, parent = sys.argv[1], int(sys.argv[2])
try:
    import resource
except ImportError:
    resource = None

def orphaned():
    return os.getppid() != parent

def remove_job():
    # the main thread may write a progress file into it meanwhile: until it is gone
    for _ in range(100):
        shutil.rmtree(job, ignore_errors=True)
        if not os.path.exists(job):
            return
        time.sleep(0.01)

def watch_parent():
    while not orphaned():
        time.sleep(%(poll)r)
    remove_job()
    os._exit(70)

threading.Thread(target=watch_parent, daemon=True).start()

class Progress:
    # the call's progress(fraction): written to a file the parent polls, at most every
    # %(every)r s (a write per call could cost more than the work between calls)
    def __init__(self, path):
        self.path, self.last = path, 0.0
    def __call__(self, fraction):
        now = time.monotonic()
        if now - self.last >= %(every)r or fraction >= 1.0:
            self.last = now
            with open(self.path + ".tmp", "w") as fh:
                fh.write(repr(float(fraction)))
            os.replace(self.path + ".tmp", self.path)
with open(job + "/path.pkl", "rb") as fh:
    path, package, folder = pickle.load(fh)
sys.path[:0] = path
parents = package.split(".")[:-1]
for i in range(len(parents)):
    stub = types.ModuleType(".".join(parents[:i + 1]))
    stub.__path__ = []
    sys.modules.setdefault(stub.__name__, stub)
spec = importlib.util.spec_from_file_location(package, os.path.join(folder, "__init__.py"),
                                              submodule_search_locations=[folder])
sys.modules[package] = importlib.util.module_from_spec(spec)
spec.loader.exec_module(sys.modules[package])
def serve():
    for line in iter(sys.stdin.readline, ""):
        n = line.strip()
        with open(f"{job}/in{n}.pkl", "rb") as fh:
            module, function, memory, reports = pickle.load(fh)
            kwargs = pickle.load(fh)
        if reports:
            kwargs["progress"] = Progress(f"{job}/progress{n}")
        if resource is not None and hasattr(resource, "RLIMIT_AS"):
            hard = resource.getrlimit(resource.RLIMIT_AS)[1]
            soft = hard if memory is None else memory if hard == resource.RLIM_INFINITY else min(memory, hard)
            try:
                resource.setrlimit(resource.RLIMIT_AS, (soft, hard))
            except (ValueError, OSError):  # macOS refuses some values: the call runs without the cap
                pass
        try:
            out = ("ok", getattr(importlib.import_module(module), function)(**kwargs))
        except MemoryError:
            out = ("memory",)
        except Exception as err:
            out = ("error", type(err).__name__, getattr(err, "message", str(err)), getattr(err, "stage", None))
        del kwargs
        with open(f"{job}/out{n}.tmp", "wb") as fh:
            pickle.dump(out, fh, protocol=pickle.HIGHEST_PROTOCOL)
        del out
        os.replace(f"{job}/out{n}.tmp", f"{job}/out{n}.pkl")
try:
    serve()
except BaseException:
    if os.path.isdir(job) and not orphaned():
        raise  # the parent reads the last line of log.txt
    remove_job()  # the watch thread removed files under the call's feet: it is going
    os._exit(70)
# no more requests: the parent closed them, or died (the kernel closes the pipe before the
# worker is reparented, so orphaned() may not yet say so); the parent removes it too, once done
shutil.rmtree(job, ignore_errors=True)
""".replace("%(poll)r", repr(PARENT_POLL_S)).replace("%(every)r", repr(PROGRESS_EVERY_S))


class Worker:
    """A worker interpreter that runs calls one after another, so its start-up (Python, numpy,
    scipy: 0.2-0.3 s, more than smoothing a small muscle) is paid once for many objects.

    Started by the first :meth:`call`; a crash, timeout or cancel kills it (that call raises
    :class:`SinewError`) and the next call starts a new one. :meth:`close` ends it."""

    def __init__(self):
        self._proc = None
        self._job = None
        self._calls = 0
        self._peak_kb = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    @property
    def pid(self) -> int | None:
        return None if self._proc is None else self._proc.pid

    @property
    def folder(self) -> str | None:
        return self._job

    def call(
        self,
        function: Callable,
        *,
        stage: str,
        name: str | None = None,
        timeout: float | None = None,
        memory_limit_mb: float | None = None,
        cancel: threading.Event | None = None,
        doing: str | None = None,
        progress: Callable[[float], None] | None = None,
        **kwargs: object,
    ) -> object:
        """``function(**kwargs)`` in this worker; see :func:`call_in_subprocess`."""
        if cancel is not None and cancel.is_set():
            raise SinewError("cancelled", obj=name, stage=stage)
        module = function.__module__
        doing = doing or f"running {module}.{function.__qualname__}"
        if self._proc is None:
            self._start()
        self._calls += 1
        request = os.path.join(self._job, f"in{self._calls}.pkl")
        reply = os.path.join(self._job, f"out{self._calls}.pkl")
        memory = None if memory_limit_mb is None else int(memory_limit_mb * 2**20)
        with open(request, "wb") as fh:
            pickle.dump((module, function.__qualname__, memory, progress is not None), fh)
            pickle.dump(kwargs, fh, protocol=pickle.HIGHEST_PROTOCOL)
        try:
            try:
                self._proc.stdin.write(f"{self._calls}\n".encode())
                self._proc.stdin.flush()
            except OSError:  # it died before reading the request: report how, below
                pass
            code = self._wait(reply, timeout, cancel, name, stage, doing, progress)
        except BaseException:  # timeout, cancel, KeyboardInterrupt: never leave a mesher running
            self.close(kill=True)
            raise
        if code is not None:
            message = (
                f"worker process {describe_exit(code)} while {doing}{self._peak(memory_limit_mb)}"
                f"{_last_line(self._job)}"
            )
            self.close()
            crash = _signal_name(code)
            if crash in NATIVE_CRASH_SIGNALS:
                raise WorkerCrash(message, signal_name=crash, obj=name, stage=stage)
            raise SinewError(message, obj=name, stage=stage)
        with open(reply, "rb") as fh:
            out = pickle.load(fh)
        os.remove(request)
        os.remove(reply)
        if progress is not None:
            with contextlib.suppress(FileNotFoundError):  # a call shorter than the first write has none
                os.remove(os.path.join(self._job, f"progress{self._calls}"))
        if out[0] == "error" and "bad_alloc" in str(out[2]):  # C++ (gmsh, CGAL) out of memory, as an exception
            out = ("memory",)
        if out[0] == "memory":
            raise SinewError(
                f"ran out of memory while {doing}: more than the worker's limit of "
                f"{memory_limit_mb:g} MB (parameter {MEMORY_LIMIT_PARAMETER})"
                if memory_limit_mb is not None
                else f"ran out of memory while {doing}",
                obj=name,
                stage=stage,
            )
        if out[0] == "error":
            _, kind, message, err_stage = out
            text = message if kind == "SinewError" else f"{kind}: {message}"
            raise SinewError(text, obj=name, stage=err_stage or stage)
        return out[1]

    def close(self, *, kill: bool = False) -> None:
        """End the worker (at once with ``kill``, else after its current call) and remove its files."""
        if self._proc is not None:
            if kill and self._proc.returncode is None:
                self._proc.kill()
            try:
                self._proc.stdin.close()  # end of requests: it exits
            except OSError:
                pass
            self._proc.wait()
        if self._job is not None:
            shutil.rmtree(self._job, ignore_errors=True)
        self._proc = self._job = None

    def _start(self):
        remove_folders_of_dead_parents()
        self._job = tempfile.mkdtemp(prefix=f"{FOLDER_PREFIX}{os.getpid()}_")
        self._peak_kb = None
        with open(os.path.join(self._job, "path.pkl"), "wb") as fh:
            pickle.dump(
                ([p for p in sys.path if isinstance(p, str)], __package__, str(Path(__file__).resolve().parent)), fh
            )
        with open(os.path.join(self._job, "log.txt"), "wb") as log:
            self._proc = subprocess.Popen(
                [sys.executable, "-c", _BOOTSTRAP, self._job, str(os.getpid())],
                env=WORKER_ENVIRONMENT | dict(os.environ),
                stdin=subprocess.PIPE,
                stdout=log,
                stderr=subprocess.STDOUT,
            )

    def _poll(self):
        """The worker's exit code, or None while it runs. On POSIX reaped with ``wait4``, which
        also gives its peak memory for the message."""
        if self._proc.returncode is not None or not hasattr(os, "wait4"):
            return self._proc.poll()
        try:
            pid, status, usage = os.wait4(self._proc.pid, os.WNOHANG)
        except ChildProcessError:
            return self._proc.poll()
        if pid == 0:
            return None
        self._peak_kb = usage.ru_maxrss if sys.platform != "darwin" else usage.ru_maxrss / 1024
        self._proc.returncode = os.waitstatus_to_exitcode(status)
        return self._proc.returncode

    def _peak(self, limit_mb):
        if self._peak_kb is None:
            return ""
        limit = f" (limit {limit_mb:g} MB, parameter {MEMORY_LIMIT_PARAMETER})" if limit_mb is not None else ""
        return f"; its peak memory was {self._peak_kb / 1024:.0f} MB{limit}"

    def _wait(self, reply, timeout, cancel, name, stage, doing, progress):
        """None once ``reply`` exists, or the exit code of a worker that died without it.
        ``progress``: called with each new fraction the worker wrote."""
        deadline = None if timeout is None else time.monotonic() + timeout
        delay = 0.001
        fraction_file = os.path.join(self._job, f"progress{self._calls}")
        fraction, read_at = None, time.monotonic()
        while not os.path.exists(reply):
            if progress is not None and time.monotonic() - read_at >= PROGRESS_EVERY_S:
                read_at = time.monotonic()
                now = _read_fraction(fraction_file)
                if now is not None and now != fraction:
                    fraction = now
                    progress(now)
            code = self._poll()
            if code is not None:
                return None if os.path.exists(reply) else code
            if cancel is not None and cancel.is_set():
                raise SinewError("cancelled", obj=name, stage=stage)
            if deadline is not None and time.monotonic() > deadline:
                raise SinewError(
                    f"stopped after {timeout:g} s while {doing}: the time limit per object "
                    f"(parameter {TIME_LIMIT_PARAMETER})",
                    obj=name,
                    stage=stage,
                )
            time.sleep(delay)
            delay = min(2 * delay, 0.005)
        return None


def remove_folders_of_dead_parents() -> int:
    """Remove the worker folders whose parent process is gone and that were untouched for
    :data:`STALE_FOLDER_S`, left by a run killed together with its workers; returns how many.
    POSIX only: elsewhere there is no harmless way to ask whether a process exists
    (``os.kill(pid, 0)`` ends it on Windows)."""
    if os.name != "posix":
        return 0
    removed, now = 0, time.time()
    for entry in os.scandir(tempfile.gettempdir()):
        pid = entry.name[len(FOLDER_PREFIX) :].split("_")[0]
        if not entry.name.startswith(FOLDER_PREFIX) or not pid.isdigit():
            continue
        try:
            if now - entry.stat().st_mtime < STALE_FOLDER_S:
                continue
        except OSError:  # removed meanwhile
            continue
        try:
            os.kill(int(pid), 0)
        except ProcessLookupError:
            shutil.rmtree(entry.path, ignore_errors=True)
            removed += 1
        except PermissionError:  # another user's process: alive
            pass
    return removed


def _read_fraction(path):
    """The fraction a worker wrote last (None: none yet)."""
    try:
        with open(path) as fh:
            return float(fh.read())
    except (OSError, ValueError):
        return None


def call_in_subprocess(
    function: Callable,
    *,
    stage: str,
    name: str | None = None,
    timeout: float | None = None,
    memory_limit_mb: float | None = None,
    cancel: threading.Event | None = None,
    doing: str | None = None,
    worker: Worker | None = None,
    progress: Callable[[float], None] | None = None,
    **kwargs: object,
) -> object:
    """Run ``function(**kwargs)`` (a module-level function taking and returning picklable plain
    data) in another interpreter; its exceptions, a crash, ``timeout`` (seconds), running out of
    ``memory_limit_mb`` or ``cancel`` (a ``threading.Event``, set from another thread) raise
    :class:`SinewError` for object ``name`` in ``stage`` (the caller's stage: the error names it).
    ``doing`` says what the call does, for the message of a crash or a timeout. ``progress``:
    ``function`` gets a ``progress(fraction)`` argument too, and the fractions it reports reach this
    callable (on the calling thread, at most every :data:`PROGRESS_EVERY_S` seconds).

    ``worker``: a :class:`Worker` to run it in (kept for the next call); None: a new interpreter
    for this call only. The worker is ``sys.executable`` (inside Blender: its bundled Python) with
    the caller's ``sys.path`` and this package under the caller's name for it, so core's result
    records come back as the caller's own classes."""
    options = {
        "stage": stage,
        "name": name,
        "timeout": timeout,
        "memory_limit_mb": memory_limit_mb,
        "cancel": cancel,
        "doing": doing,
        "progress": progress,
    }
    if worker is not None:
        return worker.call(function, **options, **kwargs)
    with Worker() as one:
        return one.call(function, **options, **kwargs)


def job_size(job: dict) -> int:
    """How big a job is (its faces and those of the objects it meets: an overlap job's ``later``):
    the biggest start first, so a stage does not end waiting on one big job started last."""
    return len(job["faces"]) + sum(len(later[2]) for later in job.get("later", ()))


def run_queued(
    workers: list[Worker],
    queues: list[list[int]],
    call: Callable[[int, Worker], object],
    stop: threading.Event,
) -> dict[int, object]:
    """``{k: call(k, worker)}`` for every ``k`` in ``queues``: worker ``i`` takes its own queue's
    next item, and when that is empty the last (smallest) of the longest other queue, so each
    worker keeps what it was given but none waits while work is left. One thread per worker; an
    exception in one, or Ctrl-C here, sets ``stop`` (no item starts after it) and is raised once
    every thread has returned."""
    lock, pending = threading.Lock(), [list(q) for q in queues]
    results, errors = {}, []

    def take(i):
        with lock:
            if pending[i]:
                return pending[i].pop(0)
            others = [q for q in pending if q]
            return max(others, key=len).pop() if others else None

    def work(i, worker):
        try:
            while not stop.is_set() and (k := take(i)) is not None:
                results[k] = call(k, worker)
        except BaseException as err:  # noqa: BLE001 -- handed to the caller's thread below
            errors.append(err)
            stop.set()

    threads = [threading.Thread(target=work, args=(i, w), daemon=True) for i, w in enumerate(workers)]
    for thread in threads:
        thread.start()
    try:
        for thread in threads:
            thread.join()
    except BaseException:  # Ctrl-C: the running calls see ``stop`` (their cancel), no new one starts
        stop.set()
        for thread in threads:
            thread.join()
        raise
    if errors:
        raise errors[0]
    return results


def limits_from_parameters(params: dict) -> dict[str, float | None]:
    """``{timeout, memory_limit_mb}`` for :func:`call_in_subprocess` from the parameter table's
    values (0: no limit)."""
    timeout = params[TIME_LIMIT_PARAMETER]
    memory = params[MEMORY_LIMIT_PARAMETER]
    return {"timeout": float(timeout) if timeout else None, "memory_limit_mb": float(memory) if memory else None}


_SIGNAL_MEANING = {
    "SIGSEGV": "segmentation fault: invalid memory access in native code",
    "SIGBUS": "bus error in native code",
    "SIGABRT": "aborted by native code",
    "SIGFPE": "arithmetic fault in native code",
    "SIGILL": "illegal instruction",
    "SIGKILL": "killed from outside, e.g. by the kernel when memory ran out",
}


def _signal_name(code):
    """``SIGSEGV`` for an exit code -11, None for a plain exit."""
    if code >= 0:
        return None
    try:
        return signal.Signals(-code).name
    except ValueError:
        return None


def describe_exit(code: int) -> str:
    """``crashed (SIGSEGV: segmentation fault ...)`` or ``exited with code N``."""
    if code >= 0:
        return f"exited with code {code}"
    name = _signal_name(code)
    if name is None:
        return f"crashed (signal {-code})"
    meaning = _SIGNAL_MEANING.get(name)
    return f"crashed ({name}: {meaning})" if meaning else f"crashed ({name})"


def _last_line(job):
    lines = Path(job, "log.txt").read_text(errors="replace").strip().splitlines()
    return f"; its last output: {lines[-1][:200]}" if lines else ""
