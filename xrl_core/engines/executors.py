"""Parallel execution: one interface, a local backend and a Ray backend.

An :class:`Executor` maps a task function over task chunks::

    results = executor.map(fn, tasks, shared=shared, sizes=sizes, progress=progress)

``fn(shared, task, report)`` runs one chunk and returns its result; ``report(done)`` says how
many of the chunk's ``sizes[i]`` units it has finished (the executor adds them up across chunks
and calls ``progress(done, total)``). Results come back in the order of ``tasks``. An exception
in a task is raised again in the caller as itself (an :class:`~xrl_core.foundations.errors.XRLError` keeps
its one-line message). ``fn`` must be a module-level function (it is pickled by name).

Backends (``--backend local|ray`` on the CLI, :func:`make_executor` in the core):

- :class:`LocalExecutor`: in this process when there is one worker or one task, else one child
  process per task, at most ``workers`` at once. **The one start-method policy**
  (:func:`start_method`): ``fork`` only from a single-threaded main thread (the CLI), where a
  child shares the loaded agent and data for free; ``forkserver`` otherwise (the dashboard's
  threaded server: forking a process that has other threads can copy a lock some thread holds,
  and the child deadlocks), with this package preloaded in the server so a child starts in
  milliseconds; ``spawn`` where neither exists. :func:`default_workers` is the one worker-count
  default.
- :class:`RayExecutor`: one Ray task per chunk; ``shared`` (the agent, the trajectory, ...) is
  shipped once with ``ray.put``; progress is reported as chunks complete. Ray is the optional
  extra ``xrl[ray]``; a cluster address is probed with a socket first so an unreachable one fails
  in seconds.

Either backend gives the same results: the work is split into chunks whose results do not depend
on the chunking (the rollout engine's batches are padded to a fixed size, sampled branches draw
from their own generator).
"""

from __future__ import annotations

import logging
import os
import socket
import sys
import threading
from collections.abc import Callable, Sequence
from contextlib import contextmanager
from multiprocessing.connection import wait
from typing import Any, Protocol

import multiprocessing as mp

from xrl_core.envs.spec import load_env_modules
from xrl_core.foundations.errors import ClusterError, InvalidParameterError, MissingDependencyError
from xrl_core.foundations.lazy import lazy_import
from xrl_core.foundations.plugins import load_plugins
from xrl_core.foundations.progress import ProgressFn

BACKENDS = ("local", "ray")
MAX_LOCAL_WORKERS = 2  # the default; on a shared machine more processes than cores only add switching
RAY_CONNECT_TIMEOUT_S = 3.0
# Modules a forkserver loads once, so its children start without importing them again.
FORKSERVER_PRELOAD = ("numpy", "torch", "gymnasium", "stable_baselines3", "xrl_core.agents.agent", "xrl_core.engines.jobs",
                      "xrl_core.metrics.intervals", "xrl_core.render.panels")
# Ray's environment: no usage-stats upload, nothing that reaches the network.
RAY_ENV = {"RAY_USAGE_STATS_ENABLED": "0", "RAY_DISABLE_DOCKER_CPU_WARNING": "1"}

TaskFn = Callable[[Any, Any, Callable[[int], None]], Any]


def default_workers() -> int:
    """Worker processes when the user names none: one per core, at most two."""
    return max(1, min(MAX_LOCAL_WORKERS, os.cpu_count() or 1))


def start_method() -> str:
    """``fork`` from a single-threaded main thread, else ``forkserver`` (or ``spawn``): see the module doc."""
    methods = mp.get_all_start_methods()
    single = threading.current_thread() is threading.main_thread() and threading.active_count() == 1
    if single and "fork" in methods:
        return "fork"
    return "forkserver" if "forkserver" in methods else "spawn"


def process_context(method: str | None = None):
    """The multiprocessing context of :func:`start_method` (a forkserver preloads this package)."""
    method = method or start_method()
    ctx = mp.get_context(method)
    if method == "forkserver":
        ctx.set_forkserver_preload(list(FORKSERVER_PRELOAD))
    return ctx


class Executor(Protocol):
    """Maps a task function over chunks (module doc)."""

    name: str
    remote: bool  # tasks run in other processes that share nothing with this one (ship what they need)

    @property
    def slots(self) -> int:
        """How many tasks run at once (to size chunks)."""

    def map(self, fn: TaskFn, tasks: Sequence, shared: Any = None, sizes: Sequence[int] | None = None,
            progress: ProgressFn | None = None) -> list: ...

    def close(self) -> None: ...


class _Progress:
    """Adds up each task's own count into one ``(done, total)``."""

    def __init__(self, sizes: Sequence[int], progress: ProgressFn | None) -> None:
        self.per = [0] * len(sizes)
        self.total = int(sum(sizes))
        self.progress = progress

    def set(self, i: int, done: int) -> None:
        self.per[i] = int(done)
        if self.progress is not None:
            self.progress(sum(self.per), self.total)


def _sizes(tasks: Sequence, sizes: Sequence[int] | None) -> list[int]:
    return [1] * len(tasks) if sizes is None else [int(s) for s in sizes]


# Modules the user named, and where Python finds them: a worker imports them too, and so does any fresh
# interpreter it starts (the tree engine's walker). A forkserver started earlier in the process has the
# environment of that moment, so the caller's values are sent with every task.
USER_CODE_VARS = ("XRL_PLUGINS", "XRL_ENV_MODULES", "PYTHONPATH")


def _user_code() -> dict:
    return {k: os.environ[k] for k in USER_CODE_VARS if os.environ.get(k)}


def _load_user_code(names: dict) -> None:
    """In a worker: the user's plugins and env modules, as the caller had them (a spawned or remote
    worker does not inherit them; a derived env's id resolves only once its module is imported)."""
    if not names:
        return
    os.environ.update(names)
    for entry in filter(None, names.get("PYTHONPATH", "").split(os.pathsep)):
        if entry not in sys.path:
            sys.path.append(entry)
    if not (names.get("XRL_PLUGINS") or names.get("XRL_ENV_MODULES")):
        return

    load_plugins()
    load_env_modules()


def _one_thread() -> int:
    """Small batches run faster on one torch thread than spread over busy cores; returns the old count."""
    torch = lazy_import("torch")

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    return threads


# -- local ------------------------------------------------------------------------------------
def _child(fn, shared, task, conn, forked: bool, user: dict) -> None:  # pragma: no cover - runs in the child process
    try:
        if not forked:
            _load_user_code(user)
        _one_thread()
        conn.send(("done", fn(shared, task, lambda d: conn.send(("progress", d)))))
    except BaseException as exc:  # noqa: BLE001  (the parent raises it again)
        try:
            conn.send(("error", exc))
        except Exception:  # noqa: BLE001  (an exception that cannot be pickled: its text is enough)
            conn.send(("error", RuntimeError(f"{type(exc).__name__}: {exc}")))
    finally:
        conn.close()
        if forked:  # leave at once: the parent's atexit handlers and buffers are not the child's to run
            os._exit(0)


class LocalExecutor:
    """This machine: inline, or one child process per task (module doc for the start method)."""

    name = "local"
    remote = False

    def __init__(self, workers: int | None = None, method: str | None = None) -> None:
        self.workers = default_workers() if workers is None else max(1, int(workers))
        self.method = method

    @property
    def slots(self) -> int:
        return self.workers

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        pass

    def describe(self) -> dict:
        return {"backend": "local", "workers": self.workers, "start_method": self.method or start_method()}

    def map(self, fn: TaskFn, tasks: Sequence, shared: Any = None, sizes: Sequence[int] | None = None,
            progress: ProgressFn | None = None) -> list:
        tasks = list(tasks)
        agg = _Progress(_sizes(tasks, sizes), progress)
        if self.workers == 1 or len(tasks) <= 1:
            threads = _one_thread()
            try:
                out = []
                for i, task in enumerate(tasks):
                    out.append(fn(shared, task, lambda d, i=i: agg.set(i, d)))
                return out
            finally:
                torch = lazy_import("torch")

                torch.set_num_threads(threads)
        return self._map_processes(fn, tasks, shared, agg)

    def _map_processes(self, fn, tasks, shared, agg: _Progress) -> list:
        method = self.method or start_method()
        ctx = process_context(method)
        results: list = [None] * len(tasks)
        user = _user_code()
        todo = list(range(len(tasks)))[::-1]
        running: dict = {}  # connection -> (task index, process)
        error = None
        try:
            while todo or running:
                while todo and len(running) < self.workers and error is None:
                    i = todo.pop()
                    parent, child = ctx.Pipe(duplex=False)
                    p = ctx.Process(target=_child, args=(fn, shared, tasks[i], child, method == "fork", user),
                                    daemon=True)
                    p.start()
                    child.close()
                    running[parent] = (i, p)
                if not running:
                    break
                for conn in wait(list(running)):
                    i, p = running[conn]
                    try:
                        kind, payload = conn.recv()
                    except EOFError:
                        kind, payload = "error", RuntimeError("a worker process died; rerun with --workers 1 to see why")
                    if kind == "progress":
                        agg.set(i, payload)
                        continue
                    del running[conn]
                    conn.close()
                    p.join(timeout=5)
                    if kind == "done":
                        results[i] = payload
                    else:
                        error = error or payload
        finally:
            for conn, (_, p) in running.items():
                if p.is_alive():
                    p.terminate()
                p.join(timeout=5)
                conn.close()
        if error is not None:
            raise error
        return results


# -- Ray --------------------------------------------------------------------------------------
def import_ray():
    """The ``ray`` module, or one line naming the extra to install."""
    for k, v in RAY_ENV.items():
        os.environ.setdefault(k, v)
    try:
        ray = lazy_import("ray")
    except ImportError:
        raise MissingDependencyError(
            "--backend ray needs Ray, which is not installed; install the extra: pip install 'xrl[ray]'") from None
    return ray


def parse_address(address: str) -> tuple[str, int]:
    """``HOST:PORT`` of a Ray cluster's head (its GCS port, 6379 by default)."""
    text = address.strip()
    if text.startswith("ray://"):
        raise InvalidParameterError(f"--ray-address {address}: give the head's HOST:PORT (the GCS port, e.g."
                                    " 10.0.0.5:6379), not a ray:// client address")
    host, _, port = text.rpartition(":")
    if not host or not (port.isascii() and port.isdigit()) or not 0 < int(port) < 65536 or any(c.isspace() for c in host):
        raise InvalidParameterError(f"--ray-address {address!r}: use HOST:PORT of the Ray head, e.g. 127.0.0.1:6379"
                                    " (an IPv6 host in brackets: [::1]:6379)")
    host = host[1:-1] if host.startswith("[") and host.endswith("]") else host
    if "/" in host or (":" in host and not text.startswith("[")):
        raise InvalidParameterError(f"--ray-address {address!r}: use HOST:PORT of the Ray head, e.g. 127.0.0.1:6379"
                                    " (no scheme; an IPv6 host in brackets: [::1]:6379)")
    return host, int(port)


_HTTP2_PREFACE = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n" + bytes([0, 0, 0, 4, 0, 0, 0, 0, 0])  # + empty SETTINGS


def check_reachable(address: str, timeout: float = RAY_CONNECT_TIMEOUT_S) -> None:
    """Fail in seconds, with one line, unless a gRPC server (a Ray head's GCS) answers at ``address``.

    ray.init waits far longer: about 2 minutes for a port that accepts and stays silent, 20 s for
    one that answers but is no Ray head. So: a TCP connect, then the HTTP/2 preface gRPC speaks (a
    server answers it with its SETTINGS frame); with ``RAY_USE_TLS`` only the connect.
    """
    host, port = parse_address(address)
    try:
        with socket.create_connection((host, port), timeout=timeout) as sock:
            if os.environ.get("RAY_USE_TLS", "0").lower() in ("1", "true"):
                return
            sock.sendall(_HTTP2_PREFACE)
            reply = sock.recv(9)
    except UnicodeError:  # the host name cannot be a DNS name (a label over 63 characters, ...)
        raise InvalidParameterError(f"--ray-address {address!r}: {host!r} is not a host name; use HOST:PORT of the Ray"
                                    " head, e.g. 127.0.0.1:6379") from None
    except OSError as exc:
        raise ClusterError(f"--ray-address {address}: no Ray cluster answers there ({exc.strerror or exc});"
                           " start one with `ray start --head` or check the address") from None
    if len(reply) < 4 or reply[3] != 4:  # not an HTTP/2 SETTINGS frame: no gRPC server, so no Ray head
        raise ClusterError(f"--ray-address {address}: something listens there but it is not a Ray head (its GCS"
                           " port speaks gRPC); check the address `ray start --head` printed")


@contextmanager
def _stderr_silenced():
    """Ray's C++ core writes its retries to file descriptor 2; hide them while connecting."""
    sys.stderr.flush()
    saved = os.dup(2)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 2)
        yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)
        os.close(devnull)


def _auth_error(ray) -> type | tuple:
    """Ray's token error (Ray >= 2.52; token mode is its default from 2.61), or nothing to match."""
    return getattr(ray.exceptions, "AuthenticationError", ())


def _first_sentence(exc: BaseException) -> str:
    """The cause in Ray's error, without the paragraph of advice it appends."""
    text = " ".join(str(getattr(exc, "message", None) or exc).split())
    return text.split(". ")[0].removeprefix("RPC error: ").rstrip(".")


def _token_refused_message(address: str, exc: BaseException) -> str:
    """One line for a cluster that wants a token this client lacks (or holds another one); Ray's is a paragraph."""
    fix = ("set RAY_AUTH_TOKEN to the cluster's token, or RAY_AUTH_TOKEN_PATH to a file holding it"
           " (`ray get-auth-token` on the head prints it")
    if os.environ.get("RAY_AUTH_MODE", "").strip().lower() == "disabled":  # then this client sends no token
        fix = f"this client has RAY_AUTH_MODE=disabled: unset it and {fix})"
    else:  # Ray's own error cannot tell a missing token from a cluster that runs without tokens
        fix += "; a cluster started with RAY_AUTH_MODE=disabled needs RAY_AUTH_MODE=disabled here too)"
    return (f"--ray-address {address}: this client could not authenticate to the Ray cluster ({_first_sentence(exc)});"
            f" {fix}")


def _ray_task(fn, shared, task, user):  # pragma: no cover - runs in a Ray worker
    _load_user_code(user)
    _one_thread()
    return fn(shared, task, lambda d: None)


class RayExecutor:
    """One Ray task per chunk, ``shared`` shipped once with ``ray.put`` (module doc).

    Without ``address`` a local cluster is started (and stopped by :meth:`close`); with one, the
    running cluster at that address is joined (after a socket probe). The workers import
    ``xrl_core``: on a real cluster install xrl on every node.
    """

    name = "ray"
    remote = True

    def __init__(self, address: str | None = None, num_cpus: int | None = None) -> None:
        if address:
            check_reachable(address)
        ray = import_ray()
        self.address = address
        self._started = False
        if not ray.is_initialized():
            kwargs = {"include_dashboard": False, "logging_level": logging.WARNING, "log_to_driver": False}
            if address:
                # Something that accepts connections but is no Ray head (a proxy) would make ray.init retry
                # for 20 s, printing a warning per try: a few tries, quietly, then one line.
                os.environ.setdefault("RAY_gcs_server_port_wait_time_s", str(int(RAY_CONNECT_TIMEOUT_S)))
                try:
                    with _stderr_silenced():
                        ray.init(address=address, **kwargs)
                except (ConnectionError, RuntimeError) as exc:
                    if isinstance(exc, _auth_error(ray)):
                        raise ClusterError(_token_refused_message(address, exc)) from None
                    raise ClusterError(f"--ray-address {address}: no Ray cluster answers there ({exc});"
                                       " check the address `ray start --head` printed") from None
            else:
                try:  # "local": a new cluster, even where `ray start` runs one (ray.init would join it)
                    ray.init(address="local", num_cpus=num_cpus or os.cpu_count() or 1, **kwargs)
                except _auth_error(ray) as exc:  # e.g. RAY_AUTH_TOKEN_PATH naming a missing file
                    raise ClusterError("--backend ray: Ray found no usable authentication token"
                                       f" ({_first_sentence(exc)}); point RAY_AUTH_TOKEN_PATH at a file holding a"
                                       " token, or unset it (a local cluster then makes its own in ~/.ray/auth_token)"
                                       ) from None
            self._started = True
        self._ray = ray
        self._remote = ray.remote(num_cpus=1, max_retries=0)(_ray_task)

    @property
    def slots(self) -> int:
        return max(1, int(self._ray.cluster_resources().get("CPU", 1)))

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if self._started and self._ray.is_initialized():
            self._ray.shutdown()
        self._started = False

    def describe(self) -> dict:
        return {"backend": "ray", "address": self.address or "local cluster", "cpus": self.slots}

    def map(self, fn: TaskFn, tasks: Sequence, shared: Any = None, sizes: Sequence[int] | None = None,
            progress: ProgressFn | None = None) -> list:
        ray = self._ray
        tasks = list(tasks)
        sizes = _sizes(tasks, sizes)
        agg = _Progress(sizes, progress)
        if not tasks:
            return []
        shared_ref = ray.put(shared)
        user = _user_code()
        refs = [self._remote.remote(fn, shared_ref, task, user) for task in tasks]
        index = {ref: i for i, ref in enumerate(refs)}
        results: list = [None] * len(tasks)
        pending = list(refs)
        try:
            while pending:
                done, pending = ray.wait(pending, num_returns=1)
                for ref in done:
                    i = index[ref]
                    try:
                        results[i] = ray.get(ref)
                    except ray.exceptions.RayError as exc:
                        cause = getattr(exc, "cause", None)
                        if isinstance(cause, BaseException) and not isinstance(cause, ray.exceptions.RayError):
                            raise cause from None  # the task's own error, e.g. an XRLError with its one line
                        # The worker could not run the task at all (e.g. xrl is missing on that node).
                        lines = [x.strip() for x in str(cause or exc).splitlines() if x.strip()]
                        raise ClusterError(f"a Ray worker could not run an xrl task ({lines[-1] if lines else exc!r});"
                                           " install the same xrl on every node of the cluster") from None
                    agg.set(i, sizes[i])
        finally:
            for ref in pending:
                ray.cancel(ref, force=True)
        return results


def make_executor(backend: str = "local", workers: int | None = None, ray_address: str | None = None) -> Executor:
    """The executor of ``--backend``; a Ray one joins ``ray_address`` (or starts a local cluster)."""
    if backend not in BACKENDS:
        raise InvalidParameterError(f"unknown backend {backend!r}; choose one of {', '.join(BACKENDS)}")
    if ray_address is not None and not ray_address.strip():
        raise InvalidParameterError("--ray-address is empty; give HOST:PORT of the Ray head, e.g. 127.0.0.1:6379, or drop"
                                    " it to start a local cluster")
    if backend == "local":
        if ray_address:
            raise InvalidParameterError("--ray-address needs --backend ray")
        return LocalExecutor(workers)
    if workers is not None:
        raise InvalidParameterError("--workers sets this machine's processes; with --backend ray the cluster's CPUs"
                                    " run the work, so drop --workers")
    return RayExecutor(ray_address)


def chunk_count(executor: Executor, n_items: int, per_slot: int = 2) -> int:
    """How many chunks to cut ``n_items`` into for ``executor`` (a few per slot, to balance load)."""
    if n_items <= 0:
        return 0
    return max(1, min(n_items, executor.slots * (per_slot if executor.remote else 1)))
