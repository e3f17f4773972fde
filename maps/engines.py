"""Where per-image build work runs: a local fork process pool (the default) or long-lived Ray actors.

A task is a picklable object with `task(index, state) -> result` (one map image), `task.name_of(index)` and
`task.worker_init()` (once per worker process). `state` is a dict that a worker keeps for as long as it lives,
so ONNX sessions are opened by a worker's first image and re-used for the rest, not opened per task.
`engine.run(task, indices, ordered=...)` yields `(index, result)`: in `indices` order (the builder writes
the container in map order) or as they finish (depth results, which go to files).

The Ray engine (`pip install -e ".[cluster]"`) runs one actor per worker CPU (or per GPU with `gpus=True` when
ONNX Runtime has the CUDA provider). The driver keeps a bounded window of tasks in flight, so it never holds
more than a few results: a worker that dies has its actor restarted and its tasks submitted again (counted in
`engine.retried`); deterministic tasks give the same bytes whatever ran them.
"""

from __future__ import annotations

import multiprocessing
import os
import sys
import tempfile
import time
from collections import deque
from collections.abc import Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from contextlib import contextmanager
from typing import Any, Protocol

from imloc.core.errors import ImlocError, InputError
from imloc.core.parallel import fork_pool_is_safe
from imloc.core.signals import die_with_parent, reap_descendants, restore_exit_handlers

ENGINES = ("local", "ray")
MAX_ATTEMPTS = 3  # per image: a task whose worker died this often is an error, not bad luck
IN_FLIGHT_PER_ACTOR = 2  # one running, one queued: an actor never waits for the driver's round trip
# Test hook for the fault tests: "IMAGE|MARKER" makes the worker running IMAGE exit, once (MARKER records it).


class Task(Protocol):
    def __call__(self, index: int, state: dict) -> Any: ...

    def name_of(self, index: int) -> str: ...

    def worker_init(self) -> None: ...


class BuildError(ImlocError):
    """The build engine could not finish a task (its workers kept dying, or the cluster is unreachable)."""


def make_engine(name: str = "local", workers: int | None = None, address: str | None = None, gpus: bool = False):
    """`LocalEngine` or `RayEngine` by name (`imloc pack --engine`)."""
    if name not in ENGINES:
        raise InputError(f"unknown build engine {name!r}; known: {', '.join(ENGINES)}")
    if (address is not None or gpus) and name != "ray":
        raise InputError(f"{'--ray-address' if address is not None else '--ray-gpus'} needs --engine ray")
    return LocalEngine(workers) if name == "local" else RayEngine(workers, address, gpus)


def _check_workers(workers: int | None) -> None:
    if workers is not None and workers < 1:
        raise InputError(f"--workers must be >= 1, got {workers}")


# ---------------------------------------------------------------- local fork pool

# Workers are forked and inherit the task (frames may hold closures that cannot be pickled); a spawned pool
# would need every caller's script to have a `__main__` guard.
_JOB: Task | None = None
_STATE: dict = {}


def _worker_init(parent_pid: int) -> None:
    die_with_parent(parent_pid)  # no orphan computing on after a kill -9 of `imloc pack`
    _STATE.clear()
    _JOB.worker_init()


def _call(index: int) -> tuple[int, Any]:
    return index, _JOB(index, _STATE)


def _call_many(indices: list[int]) -> list[tuple[int, Any]]:
    return [_call(i) for i in indices]


class LocalEngine:
    """This machine: the calling process (one worker, or when forking is unsafe) or a fork process pool."""

    name = "local"

    def __init__(self, workers: int | None = None):
        _check_workers(workers)
        self.workers = workers
        self.retried: list[str] = []  # nothing is retried locally: a dead worker fails the pool

    def run(self, task: Task, indices: Sequence[int], ordered: bool = True, default_workers: int | None = None,
            chunked: bool = False) -> Iterator[tuple[int, Any]]:
        """(index, task(index)) in `indices` order (ordered), else as they finish. workers: the engine's, else
        `default_workers`, else the CPUs. chunked: contiguous chunks per worker (neighbouring images share covisible
        views a worker caches)."""
        global _JOB
        indices = list(indices)
        workers = self.workers or default_workers or os.cpu_count() or 1
        workers = max(1, min(workers, len(indices) or 1))
        if workers == 1 or len(indices) < 2 or not fork_pool_is_safe():
            state: dict = {}
            for i in indices:
                yield i, task(i, state)
            return
        _JOB = task
        pool = ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("fork"),
                                   initializer=_worker_init, initargs=(os.getpid(),))
        finished = False
        try:
            chunk = max(1, len(indices) // (4 * workers)) if chunked else 1
            if ordered:
                yield from pool.map(_call, indices, chunksize=chunk)
            else:  # one slow first image must not hold back the results (and the progress) of the others
                futures = [pool.submit(_call_many, indices[k:k + chunk]) for k in range(0, len(indices), chunk)]
                for future in as_completed(futures):
                    yield from future.result()
            finished = True
        finally:
            if finished:
                pool.shutdown(wait=True)
            else:  # interrupted, failed or abandoned: the results in flight are not needed
                _stop_now(pool)
            _JOB = None

    def summary(self) -> str:
        return f"local: {self.workers or 'default'} workers"


def _stop_now(pool: ProcessPoolExecutor, timeout_s: float = 1.0) -> None:
    """End the pool's workers without waiting for their tasks (waiting for the images in flight made Ctrl-C take
    17 s). Python < 3.14 has no public way to reach the worker processes."""
    processes = list((getattr(pool, "_processes", None) or {}).values())
    for p in processes:
        try:
            p.terminate()  # the workers' SIGTERM is the default action (die_with_parent): immediate
        except (OSError, ValueError):  # already gone or closed
            pass
    pool.shutdown(wait=False, cancel_futures=True)
    for p in processes:
        try:
            p.join(timeout_s)
            if p.is_alive():
                p.kill()
        except (OSError, ValueError, AssertionError):
            pass


# ---------------------------------------------------------------- Ray


@contextmanager
def _stderr_held_back() -> Iterator[None]:
    """File descriptor 2 into a discarded file while Ray starts: its C++ core logs there before any log level applies
    (Ray 2.61 on a new home: "Generated new authentication token ..."), which would break pack's one-line answers."""
    sys.stderr.flush()
    saved = os.dup(2)
    try:
        with tempfile.TemporaryFile() as sink:
            os.dup2(sink.fileno(), 2)
            try:
                yield
            finally:
                os.dup2(saved, 2)
    finally:
        os.close(saved)


def import_ray():
    try:
        import ray
    except ImportError:
        raise InputError('--engine ray needs Ray: pip install -e ".[cluster]" (or pip install "ray>=2.9,<3")') \
            from None
    return ray


class _Worker:
    """Ray actor body: keeps the current task (fetched once from the object store) and the worker state."""

    def __init__(self):
        import cv2

        cv2.setNumThreads(1)  # a fresh process: safe here, and the actors already use every CPU
        self.key, self.task, self.state = None, None, {}

    def run(self, key: str, boxed: list, index: int):
        if key != self.key:  # boxed: a list, so Ray does not fetch the task for every call
            import ray

            self.key, self.task = key, ray.get(boxed[0])
            self.task.worker_init()
        return self.task(index, self.state)

    def ping(self) -> None:
        return None


def blas_threads() -> int:
    """Threads numpy's BLAS uses in this process: its environment's setting, else one per usable CPU (OpenBLAS's
    rule). Float32 matrix products (the matcher's descriptor similarities) round differently with another thread
    count, so Ray's actors, which Ray would give one, run with this one: the map is the local engine's, bit for bit."""
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS"):
        if os.environ.get(var, "").strip().isdigit() and int(os.environ[var]) > 0:
            return int(os.environ[var])
    return min(64, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1)


class RayEngine:
    """Ray actors on a local instance (`address=None` starts one, or joins the one this process started) or
    a cluster (`auto`, `HOST:PORT`)."""

    name = "ray"

    def __init__(self, workers: int | None = None, address: str | None = None, gpus: bool = False):
        _check_workers(workers)
        ray = self.ray = import_ray()
        self._owns_instance = False  # a local instance this engine started: close() shuts it down
        if not ray.is_initialized():
            if address is None:  # a local instance of ours: its processes must not outlive a killed driver
                reap_descendants()
            try:
                with _stderr_held_back():
                    ray.init(address=address, include_dashboard=False, log_to_driver=False, logging_level="ERROR",
                             num_cpus=workers if address is None else None)
            except (ConnectionError, RuntimeError, ValueError) as e:
                raise BuildError(f"cannot start or reach Ray at {address or 'a new local instance'}: "
                                 f"{str(e).splitlines()[0]}") from None
            restore_exit_handlers()  # ray.init installs a SIGTERM handler that skips the cleanup
            self._owns_instance = address is None
        resources = ray.cluster_resources()
        self.gpus = gpus
        if gpus and not (_cuda_provider() and resources.get("GPU", 0) >= 1):
            raise InputError("--ray-gpus needs GPUs in the Ray cluster and ONNX Runtime's CUDA provider "
                             "(pip install onnxruntime-gpu)")
        self.workers = workers or int(resources.get("GPU" if self.gpus else "CPU", 1))
        self.retried: list[str] = []
        self.tasks_run = 0
        self._actors: list | None = None

    def actors(self) -> list:
        if self._actors is None:
            threads = str(blas_threads())
            opts = {"num_cpus": 1, "num_gpus": 1 if self.gpus else 0, "max_restarts": -1, "max_task_retries": 0,
                    "runtime_env": {"env_vars": {"OPENBLAS_NUM_THREADS": threads, "OMP_NUM_THREADS": threads}}}
            cls = self.ray.remote(**opts)(_Worker)
            self._actors = [cls.remote() for _ in range(self.workers)]
        return self._actors

    def ping_s(self, n: int = 50) -> float:
        """Mean seconds of a no-op task's round trip (driver -> actor -> driver), after one warm-up each."""
        actors = self.actors()
        self.ray.get([a.ping.remote() for a in actors])
        t0 = time.perf_counter()
        for k in range(n):
            self.ray.get(actors[k % len(actors)].ping.remote())
        return (time.perf_counter() - t0) / n

    def run(self, task: Task, indices: Sequence[int], ordered: bool = True, default_workers: int | None = None,
            chunked: bool = False) -> Iterator[tuple[int, Any]]:
        """(index, task(index)) in `indices` order (ordered) or as they finish; at most a window of results is
        held. chunked: each actor takes contiguous chunks (neighbouring images share covisible views)."""
        ray = self.ray
        from ray.exceptions import RayActorError, RayTaskError, WorkerCrashedError

        lost = (RayActorError, WorkerCrashedError) + tuple(
            getattr(ray.exceptions, n) for n in ("ActorUnavailableError", "ActorDiedError", "ObjectLostError")
            if hasattr(ray.exceptions, n))  # a result lost with its node is computed again, like a dead worker's
        indices = list(indices)
        if not indices:
            return
        actors = self.actors()
        task_ref = ray.put(task)
        key = f"{id(task)}-{time.monotonic_ns()}"
        n, na = len(indices), len(actors)
        chunk = max(1, n // (4 * na)) if chunked and not ordered else 1
        window = n if not ordered else max(2 * IN_FLIGHT_PER_ACTOR * na, 4)
        queues = [deque() for _ in actors]  # positions each actor will run next (retries go first)
        inflight = [0] * na
        pending: dict = {}  # ObjectRef -> (position, actor)
        attempts = [0] * n
        done: dict[int, Any] = {}
        next_new = next_out = 0
        while next_out < n:
            for a in range(na):
                while inflight[a] < IN_FLIGHT_PER_ACTOR:
                    if not queues[a] and next_new < n and next_new - next_out < window:
                        stop = min(n, next_new + chunk)
                        queues[a].extend(range(next_new, stop))
                        next_new = stop
                    if not queues[a]:
                        break
                    pos = queues[a].popleft()
                    attempts[pos] += 1
                    pending[actors[a].run.remote(key, [task_ref], indices[pos])] = (pos, a)
                    inflight[a] += 1
            ready, _ = ray.wait(list(pending), num_returns=1)
            for ref in ready:
                pos, a = pending.pop(ref)
                inflight[a] -= 1
                try:
                    result = ray.get(ref)
                except lost:
                    name = task.name_of(indices[pos])
                    self.retried.append(name)
                    if attempts[pos] >= MAX_ATTEMPTS:
                        raise BuildError(f"{name}: its Ray worker died {attempts[pos]} times; giving up") from None
                    self._wait_alive(actors[a], lost)
                    queues[a].appendleft(pos)  # the restarted actor takes it again; its order is kept
                    continue
                except RayTaskError as e:  # the task's own error (an ImlocError keeps its one line)
                    cause = getattr(e, "cause", None)
                    raise (cause if isinstance(cause, Exception) else e) from None
                self.tasks_run += 1
                if not ordered:
                    next_out += 1
                    yield indices[pos], result
                else:
                    done[pos] = result
            while ordered and next_out in done:
                yield indices[next_out], done.pop(next_out)
                next_out += 1
        del task_ref

    def _wait_alive(self, actor, lost: tuple, timeout_s: float = 120.0) -> None:
        """Block until a dead worker's actor has restarted (calls made meanwhile may fail, and would be counted)."""
        t_end = time.monotonic() + timeout_s
        while time.monotonic() < t_end:
            try:
                self.ray.get(actor.ping.remote(), timeout=30)
                return
            except lost:
                time.sleep(0.2)
            except self.ray.exceptions.GetTimeoutError:
                pass
        raise BuildError(f"a Ray worker died and its actor did not restart within {timeout_s:.0f} s")

    def summary(self) -> str:
        retried = ""
        if self.retried:
            names = sorted(set(self.retried))
            retried = (f"; {len(self.retried)} task(s) retried after a worker died: "
                       f"{', '.join(names[:5])}{' ...' if len(names) > 5 else ''}")
        return f"ray: {self.workers} actors{' (GPU)' if self.gpus else ''}, {self.tasks_run} tasks{retried}"

    def close(self) -> None:
        """End the actors, and the local Ray instance if this engine started it (else it stays up for whoever
        started it): now, not in Ray's exit hook, which sleeps 0.5 s first (a Ctrl-C took 2.6 s, now 2)."""
        for a in self._actors or []:
            self.ray.kill(a)
        self._actors = None
        if self._owns_instance:
            self.ray.shutdown()
            self._owns_instance = False


def _cuda_provider() -> bool:
    import onnxruntime

    return "CUDAExecutionProvider" in onnxruntime.get_available_providers()
