"""Parallel and distributed runs on Dask distributed: one `Runner` for every use.

Batch identification, multi-start fits, IFT stability studies and design yield
all run many independent tasks. They share this module, so ``--scheduler`` and
``--workers`` mean the same on every command:

* no ``--scheduler`` (and no ``IPMC_DASK_SCHEDULER`` in the environment): a
  `distributed.LocalCluster` with one single-threaded worker *process* per core
  (``--workers N`` to choose; CasADi functions are not thread-safe to share and
  hold the GIL, so processes, not threads);
* ``--scheduler tcp://host:8786`` (or the environment variable): connect to a
  running Dask scheduler, e.g. one started by dask-jobqueue on a SLURM cluster;
* ``--scheduler none``: serial, in this process (also what tests use where
  Dask is not the point).

Tasks should carry small descriptions (file paths, seeds, start vectors) and
build their CasADi graphs on the worker; graphs and per-worker objects are
cached in the worker process (`worker_cache`), and anything large that all
tasks share is sent once with `Runner.share` (scattered to every worker).

Progress: the Dask progress bar on a terminal (a tqdm bar in serial mode), one
line per finished task otherwise (logs, CI, batch jobs).

A first Ctrl-C cancels the pending tasks and closes the client and the local
cluster within a bounded time; any worker process left behind is then killed,
so an interrupted run leaves no orphan.
"""

from __future__ import annotations

import os
import signal
import sys
import threading
import time
import uuid
from collections.abc import Callable, Hashable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any, TextIO

from .errors import InputError

__all__ = [
    "SCHEDULER_ENV",
    "TaskOutcome",
    "Runner",
    "add_arguments",
    "runner_from_args",
    "resolve_scheduler",
    "default_workers",
    "worker_cache",
    "dask_setup",
]

#: Environment variable naming the default scheduler address (or ``none``).
SCHEDULER_ENV = "IPMC_DASK_SCHEDULER"

# Seconds a closing client / local cluster may take before its processes are killed.
_CLOSE_TIMEOUT = 10.0

#: Dask settings of the LocalCluster a `Runner` starts (its scheduler and worker processes).
#:
#: * ``MALLOC_TRIM_THRESHOLD_`` unset: Dask sets it to 64 KiB in every worker so that
#:   freed memory goes back to the system at once; our tasks allocate and free the
#:   same few megabytes of CasADi work and Jacobian arrays at every evaluation, and
#:   with that setting each allocation faults its pages in again (measured on the
#:   16-strip batch: 10x the page faults, 1.2 s more system CPU and 1.9 s more CPU in
#:   all per 23 s of fits). Unset, glibc's own threshold applies, as in a serial run.
#:   Dask's ``OMP_NUM_THREADS=1`` and the like stay: one thread per worker process.
#: * ``worker-saturation`` 1.0: a worker is sent its next task when it finishes one.
#:   Dask's default 1.1 gives a single-threaded worker two tasks at a time, so near the
#:   end of a batch one worker can sit idle while a task waits behind another one's
#:   fit of a second or more.
#: * the workers' statistical profiler off and the system monitors sampling every 2 s
#:   instead of 0.5 s: with one worker per core, every cycle Dask's own threads use is
#:   taken from a fit. Measured over 8.4 s of fits on one worker: the worker's other
#:   threads used 0.53 s of CPU (0.21 s with these settings), the client process
#:   (scheduler and nannies) 0.39 s (0.22 s). The dashboard's profile page stays empty.
_LOCAL_CLUSTER_CONFIG = {"distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None,
                         "distributed.scheduler.worker-saturation": 1.0,
                         "distributed.worker.profile.enabled": False,
                         "distributed.admin.system-monitor.interval": "2s"}

# Objects cached in this (worker) process, see `worker_cache`.
_CACHE: dict[Hashable, Any] = {}
_CACHE_MAX = 32


def default_workers() -> int:
    """Number of cores this process may run on (the default ``--workers``)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def resolve_scheduler(scheduler: str | None) -> str:
    """The scheduler to use: ``"none"``, ``"local"`` or an address.

    Parameters
    ----------
    scheduler : str or None
        ``--scheduler`` as given; None falls back to ``IPMC_DASK_SCHEDULER``
        and then to ``"local"`` (a LocalCluster).

    Returns
    -------
    str
        ``"none"`` (serial in-process), ``"local"`` (LocalCluster) or a
        scheduler address such as ``tcp://10.0.0.5:8786``.

    Raises
    ------
    ipmc_opt.InputError
        For an empty value.
    """
    source = "--scheduler"
    if scheduler is None:
        scheduler = os.environ.get(SCHEDULER_ENV) or "local"
        source = SCHEDULER_ENV
    text = str(scheduler).strip()
    if not text:
        raise InputError(f"{source} is empty; give a scheduler address (tcp://host:8786), 'local' or 'none'")
    if text.lower() in ("none", "serial"):
        return "none"
    if text.lower() == "local":
        return "local"
    if "://" not in text and ":" not in text:
        raise InputError(f"{source} {text!r} is not a scheduler address; give tcp://host:port (e.g. tcp://10.0.0.5:8786), "
                         f"'local' for a LocalCluster or 'none' to run serially")
    return text


def add_arguments(parser: Any) -> None:
    """Add ``--scheduler`` and ``--workers`` to an argparse (sub)parser.

    Parameters
    ----------
    parser : argparse.ArgumentParser
        The subcommand's parser.
    """
    parser.add_argument("--scheduler", metavar="ADDRESS", default=None,
                        help=f"Dask scheduler address (tcp://host:8786), 'local' (a LocalCluster, the default) or "
                             f"'none' (serial, in this process); default from ${SCHEDULER_ENV}")
    parser.add_argument("--workers", metavar="N", default=None,
                        help="worker processes of the LocalCluster (default: one per core; ignored with an address)")


def _workers_arg(value: Any) -> int | None:
    if value is None:
        return None
    try:
        n = int(value)
    except (TypeError, ValueError):
        raise InputError(f"--workers {value!r} is not an integer; give the number of worker processes (>= 1)") from None
    if n < 1 or n > 4096:
        raise InputError(f"--workers {n} is out of range; give 1 to 4096 worker processes")
    return n


def runner_from_args(args: Any, label: str, progress: bool | None = None) -> "Runner":
    """A `Runner` from the parsed ``--scheduler`` / ``--workers`` options.

    Parameters
    ----------
    args : argparse.Namespace
        Parsed arguments with ``scheduler`` and ``workers``.
    label : str
        Name of the command in progress lines (e.g. ``"ipmc identify-batch"``).
    progress : bool, optional
        Show progress (default: unless ``args.quiet``).

    Returns
    -------
    Runner
        Not yet started (use it as a context manager).
    """
    if progress is None:
        progress = not getattr(args, "quiet", False)
    return Runner(scheduler=getattr(args, "scheduler", None), workers=_workers_arg(getattr(args, "workers", None)),
                  label=label, progress=progress)


def worker_cache(key: Hashable, build: Callable[[], Any]) -> Any:
    """Return the object cached in this process under ``key``, building it once.

    Tasks use it to build CasADi functions or residual problems once per worker
    process instead of once per task (or pickling them per task). The cache
    keeps the most recent entries (bounded, so a long-lived worker does not
    grow without limit).

    Parameters
    ----------
    key : hashable
        Identifies the object (e.g. a token of the shared data and options).
    build : callable
        Called without arguments when ``key`` is not cached.

    Returns
    -------
    object
    """
    try:
        value = _CACHE.pop(key)
    except KeyError:
        value = build()
    _CACHE[key] = value  # most recent last
    while len(_CACHE) > _CACHE_MAX:
        _CACHE.pop(next(iter(_CACHE)))
    return value


def dask_setup(worker: Any = None) -> None:
    """Dask preload hook of the LocalCluster's worker processes: ignore Ctrl-C.

    A terminal's Ctrl-C reaches every process of the foreground group; the
    client shuts its local workers down itself (`Runner.close`), so a worker
    must not die of the signal first with a traceback of its own. Dask calls
    this in each worker process, also in one the nanny restarts.

    Parameters
    ----------
    worker : distributed.Worker, optional
        The worker (unused).
    """
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, signal.SIG_IGN)


@dataclass
class TaskOutcome:
    """What one task produced.

    Attributes
    ----------
    index : int
        Position of the task in the submitted sequence.
    value : object
        The task's return value (None when it raised).
    error : BaseException or None
        The exception the task raised (or the reason it was lost, e.g. a worker
        that died more often than Dask allows).
    seconds : float
        Wall time from submission to completion seen by the client [s].
    """

    index: int
    value: Any = None
    error: BaseException | None = None
    seconds: float = 0.0

    @property
    def ok(self) -> bool:
        """True when the task returned normally."""
        return self.error is None


class Runner:
    """Run independent tasks serially, on a LocalCluster or on a Dask scheduler.

    Use as a context manager; `map` yields `TaskOutcome` objects in completion
    order, so results can be written as each finishes.

    Parameters
    ----------
    scheduler : str, optional
        ``"none"`` (serial in-process), ``"local"`` (LocalCluster) or a
        scheduler address; None reads ``IPMC_DASK_SCHEDULER`` and defaults to
        ``"local"``.
    workers : int, optional
        Worker processes of the LocalCluster (default: one per core).
    label : str, optional
        Name shown in progress lines.
    progress : bool, optional
        Show progress: a bar on a terminal, a line per task otherwise.
    stream : file, optional
        Where progress lines go (default ``sys.stderr``).

    Examples
    --------
    >>> with Runner(scheduler="none", progress=False) as run:
    ...     sorted(o.value for o in run.map(abs, [-1, -2]))
    [1, 2]
    """

    def __init__(self, scheduler: str | None = None, workers: int | None = None, label: str = "ipmc",
                 progress: bool = True, stream: TextIO | None = None) -> None:
        self.scheduler = resolve_scheduler(scheduler)
        self.workers = _workers_arg(workers)
        self.label = label
        self.progress = bool(progress)
        self.stream = stream
        self.client = None
        self.cluster = None
        self._futures: list = []
        self._before: set[int] | None = None  # processes before our LocalCluster started (None: none started)

    # ---- life cycle ------------------------------------------------------------------
    @property
    def serial(self) -> bool:
        """True when tasks run in this process."""
        return self.scheduler == "none"

    def describe(self) -> str:
        """Where the tasks run, for the log."""
        if self.serial:
            return "serially in this process (--scheduler none)"
        if self.scheduler == "local":
            n = self.workers or default_workers()
            return f"on a local Dask cluster of {n} worker process{'es' if n != 1 else ''}"
        return f"on the Dask scheduler {self.scheduler}"

    def __enter__(self) -> "Runner":
        if self.serial:
            return self
        import logging

        try:
            import dask
            from distributed import Client, LocalCluster
        except ImportError as exc:  # pragma: no cover - dask is a dependency
            raise InputError(f"Dask distributed is not installed ({exc}); pip install 'dask[distributed]' "
                             f"or run with --scheduler none") from None
        if self.scheduler == "local":
            n = self.workers or default_workers()
            # Processes that exist already are not ours to kill on close (e.g. a cluster a test started).
            self._before = {p.pid for p in _descendants()}
            # One single-threaded worker process per core; the dashboard on a free port (8787 may be
            # taken by another user's cluster on a shared machine); task errors are reported by `map`,
            # not by the worker logs; workers ignore Ctrl-C (dask_setup) because close() ends them.
            # A Ctrl-C while the cluster starts is held until it has started, then acted on, so
            # that no half-started worker is left behind.
            pressed: list[int] = []
            previous = None
            if threading.current_thread() is threading.main_thread():
                previous = signal.signal(signal.SIGINT, lambda signum, frame: pressed.append(signum))
            try:
                with dask.config.set(_LOCAL_CLUSTER_CONFIG):
                    self.cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=":0",
                                                silence_logs=logging.CRITICAL, preload=["ipmc_opt.parallel"])
            except BaseException:
                self.close()
                raise
            finally:
                if previous is not None:
                    signal.signal(signal.SIGINT, previous)
            if pressed:
                self.close(interrupted=True)
                raise KeyboardInterrupt
            try:
                self.client = Client(self.cluster)
            except BaseException:
                self.close()
                raise
        else:
            try:
                self.client = Client(self.scheduler, timeout="20s")
            except (OSError, TimeoutError) as exc:
                raise InputError(f"--scheduler {self.scheduler}: cannot connect to a Dask scheduler there ({exc}); "
                                 f"check the address, or use --scheduler local / none") from None
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close(interrupted=exc_type is not None and issubclass(exc_type, KeyboardInterrupt))

    def close(self, interrupted: bool = False) -> None:
        """Cancel what is pending, close the client and the local cluster, kill leftovers.

        A second Ctrl-C during this bounded shutdown is ignored on purpose: an
        interrupted shutdown is what leaves orphaned worker processes.
        """
        if self.client is None and self.cluster is None and self._before is None:
            return
        previous = None
        if threading.current_thread() is threading.main_thread():
            previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
        if interrupted:
            # Tearing down mid-operation makes the in-process scheduler's pending coroutines end in
            # errors that asyncio and Dask would log as tracebacks; the user asked to stop and has
            # the one-line "interrupted" message instead.
            import logging

            for name in ("asyncio", "distributed", "tornado"):
                logging.getLogger(name).setLevel(logging.CRITICAL + 1)
        try:
            # Only the local cluster's processes are ours to clean up; a remote scheduler's are not.
            children = [p for p in _descendants() if p.pid not in self._before] if self._before is not None else []
            if self.client is not None:
                try:
                    pending = [f for f in self._futures if not f.done()]
                    if pending:
                        self.client.cancel(pending, force=True)
                except Exception:  # the scheduler may already be gone; closing is what matters
                    pass
                try:
                    self.client.close(timeout=_CLOSE_TIMEOUT)
                except Exception:
                    pass
            if self.cluster is not None:
                try:
                    self.cluster.close(timeout=_CLOSE_TIMEOUT)
                except Exception:
                    pass
            _kill(children)
        finally:
            self.client = None
            self.cluster = None
            self._before = None
            self._futures = []
            if previous is not None:
                signal.signal(signal.SIGINT, previous)
        if interrupted:
            self.log("interrupted: pending tasks cancelled, workers shut down")

    # ---- work ------------------------------------------------------------------------
    def share(self, obj: Any) -> Any:
        """Send ``obj`` once to every worker; pass the returned handle to tasks.

        In serial mode the object itself is returned. On Dask the handle is a
        future of the scattered data: tasks receive the object, but it is not
        pickled again for each task.
        """
        if self.serial:
            return obj
        self._need_client()
        return self.client.scatter(obj, broadcast=True, hash=False)

    def map(self, fn: Callable[..., Any], items: Sequence[Any], *shared: Any,
            names: Sequence[str] | None = None, describe: Callable[[TaskOutcome], str] | None = None) -> Iterator[TaskOutcome]:
        """Run ``fn(item, *shared)`` for every item; yield outcomes as they finish.

        Parameters
        ----------
        fn : callable
            Importable function (workers import it by name).
        items : sequence
            One small, picklable description per task.
        *shared
            Extra arguments common to all tasks (handles from `share`, or small
            objects).
        names : sequence of str, optional
            Task names for progress lines (default ``task k``).
        describe : callable, optional
            ``describe(outcome) -> str`` for the progress line of a finished
            task (default: its name and "done" / the error).

        Yields
        ------
        TaskOutcome
            In completion order; a task that raised yields its exception in
            ``error`` and the others go on.
        """
        items = list(items)
        names = [f"task {k + 1}" for k in range(len(items))] if names is None else [str(n) for n in names]
        if len(names) != len(items):
            raise InputError(f"{len(names)} task names for {len(items)} tasks")
        if not items:
            return
        if self.serial:
            yield from self._map_serial(fn, items, shared, names, describe)
        else:
            yield from self._map_dask(fn, items, shared, names, describe)

    def _map_serial(self, fn, items, shared, names, describe) -> Iterator[TaskOutcome]:
        bar = self._tqdm(len(items))
        try:
            for k, item in enumerate(items):
                t0 = time.perf_counter()
                try:
                    out = TaskOutcome(k, fn(item, *shared), None, 0.0)
                except Exception as exc:  # reported per task; the others go on
                    out = TaskOutcome(k, None, exc, 0.0)
                out.seconds = time.perf_counter() - t0
                self._report(out, k + 1, len(items), names, describe, bar)
                yield out
        finally:
            if bar is not None:
                bar.close()

    def _map_dask(self, fn, items, shared, names, describe) -> Iterator[TaskOutcome]:
        from distributed import as_completed

        self._need_client()
        token = uuid.uuid4().hex[:8]
        prefix = getattr(fn, "__name__", "task").strip("_") or "task"
        t0 = time.perf_counter()
        # pure=False: every task runs even when two items happen to be equal; the key names
        # the task in the dashboard. A task lost with its worker is rescheduled by Dask itself.
        futures = [self.client.submit(fn, item, *shared, key=f"{prefix}-{token}-{k}", pure=False)
                   for k, item in enumerate(items)]
        self._futures.extend(futures)
        index = {f.key: k for k, f in enumerate(futures)}
        bar_thread = self._dask_bar(futures)
        done = 0
        for fut in as_completed(futures):
            k = index[fut.key]
            try:
                out = TaskOutcome(k, fut.result(), None)
            except Exception as exc:  # task error or KilledWorker: reported, the others go on
                out = TaskOutcome(k, None, exc)
            out.seconds = time.perf_counter() - t0
            fut.release()
            done += 1
            self._report(out, done, len(items), names, describe, None if bar_thread is None else False)
            yield out
        if bar_thread is not None:
            bar_thread.join(timeout=2.0)
            self._write("\n")

    def _need_client(self) -> None:
        if self.client is None:
            raise RuntimeError("Runner is not started; use it as `with Runner(...) as run:`")

    # ---- progress --------------------------------------------------------------------
    def _terminal(self) -> bool:
        stream = self.stream or sys.stderr
        return bool(self.progress and hasattr(stream, "isatty") and stream.isatty())

    def _tqdm(self, total: int):
        if not self._terminal():
            return None
        from tqdm.auto import tqdm

        return tqdm(total=total, desc=self.label, unit="task", leave=False, file=self.stream or sys.stderr)

    def _dask_bar(self, futures) -> threading.Thread | None:
        if not self._terminal():
            return None
        from distributed.diagnostics.progressbar import TextProgressBar

        # The Dask text bar blocks until the tasks finish, so it runs beside the loop that
        # collects (and writes) the results.
        address = self.client.scheduler.address
        thread = threading.Thread(target=_quiet_bar, args=(TextProgressBar, futures, address), daemon=True)
        thread.start()
        return thread

    def _report(self, out: TaskOutcome, done: int, total: int, names, describe, bar) -> None:
        if not self.progress:
            return
        if bar is not None:
            if bar is not False:
                bar.update(1)
            return
        text = describe(out) if describe is not None else ("done" if out.ok else f"failed: {_one_line(out.error)}")
        when = f"{out.seconds:.1f} s" if self.serial else f"{out.seconds:.1f} s after submission"
        self.log(f"[{done}/{total}] {names[out.index]}: {text} ({when})")

    def log(self, text: str) -> None:
        """Print ``label: text`` on the progress stream (when progress is on)."""
        if self.progress:
            self._write(f"{self.label}: {text}\n")

    def _write(self, text: str) -> None:
        stream = self.stream or sys.stderr
        try:
            stream.write(text)
            stream.flush()
        except (OSError, ValueError):
            pass


def _quiet_bar(bar_class, futures, address) -> None:
    try:
        bar_class(futures, scheduler=address)
    except Exception:  # a bar that cannot draw (scheduler gone on Ctrl-C) must not disturb the run
        pass


def _one_line(exc: BaseException | None) -> str:
    text = " ".join(str(exc).split()) if exc is not None else ""
    return f"{type(exc).__name__}: {text}" if exc is not None and not text else text


def _descendants() -> list:
    try:
        import psutil

        return psutil.Process().children(recursive=True)
    except Exception:
        return []


def _kill(processes: Iterable) -> None:
    """Terminate, then kill, the processes still running among ``processes``."""
    try:
        import psutil
    except ImportError:  # pragma: no cover - psutil comes with distributed
        return

    def running(p) -> bool:
        try:
            # multiprocessing's resource tracker ignores SIGTERM by design and exits with this
            # process (its pipe closes); it is not a worker.
            return (p.is_running() and p.status() != psutil.STATUS_ZOMBIE
                    and not any("resource_tracker" in part for part in p.cmdline()))
        except psutil.Error:
            return False

    alive = [p for p in processes if running(p)]
    for p in alive:
        try:
            p.terminate()
        except psutil.Error:
            pass
    _, alive = psutil.wait_procs(alive, timeout=3.0)
    for p in alive:
        try:
            p.kill()
        except psutil.Error:
            pass
    if alive:
        psutil.wait_procs(alive, timeout=3.0)
