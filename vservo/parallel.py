"""Scale-out: one ordered `map` run inline, on a local process pool or on a Ray cluster, with the serial result.

    with open_executor(workers=4) as ex:             # or ray_address="local" | "auto" | "ray://host:10001" | "host:6379"
        out = ex.map(fn, items)                      # == [fn(item) for item in items]
        data = ex.share(big)                         # shipped once per worker process
        parts = ex.map(fn2, batches, shared=data)    # == [fn2(big, b) for b in batches]
        total = sum(parts[1:], parts[0])             # the caller reduces, in item order (map-reduce)

The contract that makes every backend return exactly the serial loop's list: `fn` is a module-level
function (imported by name in the workers); items, results and the shared object pickle (numpy
arrays do); fn(item) depends on its arguments only — a worker runs any subset of the items, in any
order, in a process that may have run other items before.  Results come back in item order; any
reduction over them is the caller's, in that fixed order, so a sum of per-batch normal equations
is the same for any number of workers and on Ray.

Shared objects: `share(obj)` pickles obj once and returns a handle usable in any number of `map`
calls; `map(…, shared=obj)` with a plain object shares it for that call.  Each worker process
deserialises it once (on its first task that needs it) and keeps it: the pool through a pickle file
in a temporary folder of this executor (kept until the executor closes), Ray through its object
store (`ray.put` once, `ray.get` once per worker process, then copied as the pool's pickle gives it:
the store's arrays are read-only, another type to numba, for which each worker would compile every
kernel again instead of loading the cached ones).  The object is read-only to fn, except
for caches it builds of itself on first use (resolvers, a simulator scene) that do not change fn's
results; inline, fn gets the object itself.

Backends:
- inline (workers = 1, no Ray): the loop in this process, with BLAS pinned to one thread for the
  block (restored afterwards), as in the workers: small-matrix LAPACK work (the LQR reference's
  DARE) is much faster so on a loaded machine, and inline and worker results are computed alike.
- processes: `concurrent.futures.ProcessPoolExecutor` with the "spawn" start method (fresh
  interpreters: no pybullet client or compiled kernel inherited through a fork).  Each worker pins
  BLAS/OpenMP to one thread (`pin_threads`) and ignores SIGINT: the parent decides, and any
  exception leaving the executor's block (an error, Ctrl-C, SIGTERM turned into an exception)
  terminates the workers instead of waiting for their tasks.  On Linux a worker is also killed
  when its parent dies by a signal it does not handle (prctl PR_SET_PDEATHSIG).  Workers are
  started with the stop signals held (`_spawning`): a signal never leaves one half started.
- Ray (`ray_address`; `ray` is an optional dependency, imported only here): "local" starts a local
  cluster of `workers` CPUs (all CPUs when workers = 1) and shuts it down afterwards; any other
  address goes to `ray.init(address=…)` ("auto", "host:6379", "ray://host:10001"; Ray Client needs
  `ray[client]`), which runs as many tasks at a time as it has CPUs (workers > 1 is refused there).
  A host:port that does not accept a connection within CONNECT_TIMEOUT is an error.  A process
  already connected to Ray keeps its connection (neither re-initialised nor shut down).  Every
  task is submitted at once; workers pin their BLAS threads too, and Ray's SIGTERM handler is
  replaced by the one that was there before.  Cluster nodes need the same vservo, the same machine
  type for bit-identical results (compiled kernels), and the files the tasks name.
A task's exception comes back as the original exception type and message (a Ray task's through its
`cause`); unfinished tasks are cancelled when the block is left by an exception.
"""
from __future__ import annotations

import contextlib
import ctypes
import logging
import multiprocessing
import os
import pickle
import signal
import socket
import sys
import tempfile
import threading
import uuid
from collections import OrderedDict
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

logger = logging.getLogger(__name__)

MAX_WORKERS = 64
RAY_MISSING = "--ray needs the optional dependency ray: pip install 'vservo[ray]'"
# Not NUMBA_NUM_THREADS: numba re-reads it, and a value that differs from its launched pool's (Ray resets a
# worker's environment between tasks) is an error; `numba.set_num_threads` limits the pool instead.
_THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "BLIS_NUM_THREADS",
                     "NUMEXPR_NUM_THREADS")
_KEEP_SHARED = 4  # shared objects a worker process keeps (the most recently used)
_PR_SET_PDEATHSIG = 1  # prctl(2)
CONNECT_TIMEOUT = 5.0  # s: a host:port that does not answer is an error (Ray itself retries for minutes)


def check_workers(workers) -> int:
    """`workers` as an int in 1..MAX_WORKERS; ValueError otherwise."""
    if isinstance(workers, bool) or not isinstance(workers, int) or not 1 <= workers <= MAX_WORKERS:
        raise ValueError(f"workers must be an integer in 1..{MAX_WORKERS}, got {workers!r}")
    return workers


def check_ray_address(address) -> str:
    """`address` stripped if it is one Ray takes: "local", "auto", HOST:PORT or ray://HOST:PORT (port
    1..65535); ValueError saying what is expected otherwise."""
    expected = "expected local, auto, HOST:PORT or ray://HOST:PORT"
    if not isinstance(address, str) or not address.strip():
        raise ValueError(f"--ray: {expected}, got {address!r}")
    text = address.strip()
    if text in ("local", "auto"):
        return text
    host, sep, port = text.removeprefix("ray://").rpartition(":")
    if not sep or not host.strip("[]") or not port.isdigit() or not 1 <= int(port) <= 65535 or " " in host:
        raise ValueError(f"--ray {address!r}: {expected} (a port in 1..65535)")
    return text


def _ray_address_arg(text: str) -> str:
    import argparse
    try:
        return check_ray_address(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc).removeprefix("--ray ").removeprefix("--ray: ")) from None


def add_scaleout_flags(parser) -> None:
    """`--workers N` and `--ray ADDRESS` (read back by `open_executor(args.workers, args.ray)`); an
    address that is not one of `check_ray_address`'s forms is refused by the parser."""
    from vservo.cli_types import bounded_int
    g = parser.add_argument_group("scale-out")
    g.add_argument("--workers", type=bounded_int(1, MAX_WORKERS), default=1, metavar="N",
                   help="run on N local worker processes (default 1: in this process); with --ray local, the "
                        "local cluster's CPUs (default: all)")
    g.add_argument("--ray", metavar="ADDRESS", type=_ray_address_arg,
                   help="run on Ray: local (start a cluster here), auto, host:6379 "
                   "or ray://host:10001 (needs the optional dependency ray); results equal the serial run's")


def pin_threads() -> None:
    """One BLAS/OpenMP/numba thread in this worker process (the workers are the parallelism): the libraries
    loaded now (threadpoolctl, `numba.set_num_threads`) and those loaded later (environment)."""
    for name in _THREAD_VARIABLES:
        os.environ[name] = "1"
    from threadpoolctl import threadpool_limits
    threadpool_limits(1)
    import numba
    numba.set_num_threads(1)


# ---------------------------------------------------------------------------- shared objects
@dataclass(frozen=True)
class Shared:
    """A handle to an object shipped once per worker (`Executor.share`).  `payload`: the object itself
    (inline), the path of its pickle (processes) or a one-element list holding its Ray ObjectRef (a
    nested reference, so that Ray does not fetch it again for every task)."""

    token: str
    payload: object


_cache: OrderedDict[str, object] = OrderedDict()  # token → object, in each worker process


def _load(handle: Shared):
    value = _cache.pop(handle.token, _cache)
    if value is _cache:
        if isinstance(handle.payload, str):
            value = pickle.loads(Path(handle.payload).read_bytes())
        else:
            import ray
            value = pickle.loads(pickle.dumps(ray.get(handle.payload[0])))
        while len(_cache) >= _KEEP_SHARED:
            _cache.popitem(last=False)
    _cache[handle.token] = value
    return value


def _call(fn: Callable, handle: Shared | None, item):
    """fn(item), or fn(shared, item): what a worker runs for one item."""
    return fn(item) if handle is None else fn(_load(handle), item)


def _init_process_worker() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if sys.platform.startswith("linux"):  # killed with its parent, however that ends (no orphan left blocked)
        with contextlib.suppress(OSError, AttributeError):
            ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)
    pin_threads()


_ray_pinned = False


def _ray_call(fn: Callable, handle: Shared | None, item):
    global _ray_pinned
    if not _ray_pinned:
        pin_threads()
        _ray_pinned = True
    return _call(fn, handle, item)


# ---------------------------------------------------------------------------- executors
class Executor:
    """The common part: `map` is `list(imap(…))`.  `imap` starts the tasks (a pool or Ray: at once,
    through the backend's `_submit`) and returns an iterator of their results in item order (`_result`),
    each as soon as it and those before it are done."""

    backend = ""

    def __init__(self):
        self._pending: set = set()  # every submitted task not yet collected

    def share(self, obj) -> Shared:
        """A handle to `obj` for `map(…, shared=handle)`, shipped to each worker once (module doc)."""
        return Shared(uuid.uuid4().hex, obj)

    def _handle(self, shared) -> Shared | None:
        return shared if shared is None or isinstance(shared, Shared) else self.share(shared)

    def _submit(self, fn: Callable, handle: Shared | None, item):
        """Start `_call(fn, handle, item)` in a worker; the task (a future, an ObjectRef)."""
        raise NotImplementedError

    def _result(self, task):
        """The task's result, or its exception raised as the original type and message."""
        raise NotImplementedError

    def imap(self, fn: Callable, items: Iterable, shared=None) -> Iterator:
        handle = self._handle(shared)
        with self._submitting():
            tasks = [self._submit(fn, handle, item) for item in items]
        self._pending.update(tasks)
        return self._collect(tasks)

    def _submitting(self):
        """The context the tasks are submitted in (the pool's: `_spawning`)."""
        return contextlib.nullcontext()

    def _collect(self, tasks) -> Iterator:
        for task in tasks:
            result = self._result(task)
            self._pending.discard(task)
            yield result

    def map(self, fn: Callable, items: Iterable, shared=None) -> list:
        """[fn(item) …] or, with `shared`, [fn(shared, item) …], in item order (module doc)."""
        return list(self.imap(fn, items, shared))

    def close(self, failed: bool = False) -> None:
        """Release the workers; `failed`: the block was left by an exception (unfinished tasks are ended)."""

    def describe(self) -> str:
        return self.backend


class InlineExecutor(Executor):
    backend = "inline"

    def __init__(self):
        super().__init__()
        from threadpoolctl import threadpool_limits
        self._limits = threadpool_limits(1)

    def imap(self, fn: Callable, items: Iterable, shared=None) -> Iterator:
        handle = self._handle(shared)
        for item in items:
            yield fn(item) if handle is None else fn(handle.payload, item)

    def close(self, failed: bool = False) -> None:
        self._limits.restore_original_limits()


class ProcessExecutor(Executor):
    backend = "processes"

    def __init__(self, workers: int):
        super().__init__()
        self.workers = workers
        self._folder = tempfile.TemporaryDirectory(prefix="vservo-shared-")
        self._pool = ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"),
                                         initializer=_init_process_worker)

    def share(self, obj) -> Shared:
        token = uuid.uuid4().hex
        path = Path(self._folder.name) / f"{token}.pickle"
        path.write_bytes(pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL))
        return Shared(token, str(path))

    def _submitting(self):
        return _spawning()  # a submit may start a worker

    def _submit(self, fn: Callable, handle: Shared | None, item):
        return self._pool.submit(_call, fn, handle, item)

    def _result(self, task):
        return task.result()

    def close(self, failed: bool = False) -> None:
        if failed:
            for future in self._pending:
                future.cancel()
            # the tasks that run cannot be cancelled: their processes are ended (public from Python 3.14)
            terminate = getattr(self._pool, "terminate_workers", None)
            if terminate is not None:
                terminate()
            else:
                for process in list((getattr(self._pool, "_processes", None) or {}).values()):
                    process.terminate()
        self._pool.shutdown(wait=True, cancel_futures=failed)
        self._folder.cleanup()

    def describe(self) -> str:
        return f"{self.workers} local processes"


class RayExecutor(Executor):
    backend = "ray"

    def __init__(self, workers: int, address: str):
        """`workers` > 1 only with address "local" (`open_executor` refuses the rest): the cluster's CPUs."""
        super().__init__()
        try:
            import ray
        except ImportError:
            raise ValueError(RAY_MISSING) from None
        self._ray = ray
        self._owner = not ray.is_initialized()
        if self._owner:
            if address not in ("local", "auto"):
                _check_reachable(address)
            handlers = _signal_handlers()
            ray.init(address=address, num_cpus=workers if workers > 1 else None,
                     include_dashboard=False, logging_level=logging.WARNING, log_to_driver=False)
            for signum, handler in handlers.items():  # Ray's own SIGTERM handler would end the process unasked
                signal.signal(signum, handler)
        self.address = address
        self._remote = ray.remote(_ray_call)

    def share(self, obj) -> Shared:
        return Shared(uuid.uuid4().hex, [self._ray.put(obj)])

    def _submit(self, fn: Callable, handle: Shared | None, item):
        return self._remote.remote(fn, handle, item)

    def _result(self, task):
        try:
            return self._ray.get(task)
        except self._ray.exceptions.RayTaskError as exc:
            cause = getattr(exc, "cause", None)
            if isinstance(cause, Exception):
                raise cause from exc
            raise

    def close(self, failed: bool = False) -> None:
        if failed:
            for ref in self._pending:
                with contextlib.suppress(Exception):
                    self._ray.cancel(ref, force=True)
        self._pending.clear()
        if self._owner:
            self._ray.shutdown()

    def describe(self) -> str:
        return f"Ray at {self.address}"


@contextlib.contextmanager
def _spawning() -> Iterator[None]:
    """Start worker processes in the block: a stop signal arriving meanwhile is held and raised
    again when it ends, so that no worker is left half started (a spawned interpreter whose parent
    stopped before sending it its task prints `EOFError: Ran out of input`); and SIGINT is blocked
    in this thread, a mask the workers inherit, so that a terminal's Ctrl-C (sent to every process
    of the group) never reaches a worker before its initializer ignores SIGINT.  Main thread only
    (elsewhere a no-op: only it has handlers)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    held: list[int] = []
    previous = {}
    for signum in (signal.SIGINT, signal.SIGTERM):
        handler = signal.getsignal(signum)
        if handler is not None and handler is not signal.SIG_IGN:
            previous[signum] = signal.signal(signum, lambda number, _frame: held.append(number))
    mask = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, mask)
        for signum, handler in previous.items():
            signal.signal(signum, handler)
        if held:
            signal.raise_signal(held[0])


def _signal_handlers() -> dict:
    """The Python handlers of SIGINT and SIGTERM (only the main thread can set them back)."""
    if threading.current_thread() is not threading.main_thread():
        return {}
    return {s: h for s in (signal.SIGINT, signal.SIGTERM) if (h := signal.getsignal(s)) is not None}


def _check_reachable(address: str) -> None:
    """ConnectionError unless something accepts a TCP connection at a host:port or ray://host:port address."""
    host, sep, port = address.removeprefix("ray://").rpartition(":")
    if not sep or not port.isdigit():
        return  # another form: Ray judges it
    try:
        with socket.create_connection((host.strip("[]") or "127.0.0.1", int(port)), timeout=CONNECT_TIMEOUT):
            pass
    except OSError as exc:
        raise ConnectionError(f"--ray {address}: nothing answers at {host}:{port} "
                              f"({exc.strerror or type(exc).__name__})") from None


@contextlib.contextmanager
def open_executor(workers: int = 1, ray_address: str | None = None) -> Iterator[Executor]:
    """The executor of `workers` and `ray_address` (module doc); its workers stopped on the way out."""
    workers = check_workers(workers)
    if ray_address is not None:
        ray_address = check_ray_address(ray_address)
        if ray_address != "local" and workers > 1:
            raise ValueError(f"--workers {workers} sizes a local cluster (--ray local); the cluster at --ray "
                             f"{ray_address} runs as many tasks at a time as it has CPUs")
        executor = RayExecutor(workers, ray_address)
    elif workers > 1:
        executor = ProcessExecutor(workers)
    else:
        executor = InlineExecutor()
    logger.info("running on %s", executor.describe())
    failed = True
    try:
        yield executor
        failed = False
    finally:
        executor.close(failed)
