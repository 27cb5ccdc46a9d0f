"""Run study tasks: in this process, or on a Ray cluster, behind one interface.

A *task* is one call ``fn(item)`` — e.g. one training run of the locomotion grid (all its seeds
vmapped inside the call) or one DEHB trial. A study builds its list of items, asks
:func:`make_executor` for a backend and calls :meth:`Executor.map`; the backend decides where the
calls run::

    with make_executor("ray", address="10.0.0.1:6379") as ex:
        returns = ex.map(train_run, runs, on_result=lambda i, r: record(runs[i], r))

- ``"local"`` (default): the tasks run one after another in this process. Seeds are already
  vmapped inside a task, so a second process on the same machine would only compete for the same
  cores (and compile the same program twice).
- ``"ray"``: each task is a Ray task (one CPU each by default). Without an address a private local
  Ray instance is started (and shut down by :meth:`Executor.close`); with ``address="host:port"``
  (the head node's GCS address, as printed by ``ray start --head``), ``"auto"`` (the cluster this
  machine belongs to) or ``"ray://host:10001"`` (Ray Client) the executor joins that cluster.
  Ray is an optional dependency: ``pip install hjb-toolkit[distributed]``. The cluster's nodes
  need hjb-toolkit installed (the same version), and the paths a task writes to must be on a
  filesystem every node shares (else each task's files stay on the node that ran it); a local
  instance's workers see this process's ``sys.path``.

Both backends return the results in input order, call ``on_result(index, result)`` on the host as
each task finishes (in completion order), and re-raise the first failing task as a
:class:`TaskError` naming the task. ``fn`` and ``items`` must be picklable for Ray: a module-level
function and plain data (dicts, dataclasses, numbers, strings).
"""

from __future__ import annotations

import logging
import math
import os
import socket
import sys
import time
from abc import ABC, abstractmethod
from typing import Any, Callable, Sequence

KINDS = ("local", "ray")

OnResult = Callable[[int, Any], None]
Names = Sequence[str] | Callable[[Any], str] | None


class TaskError(RuntimeError):
    """A task raised: carries the task's ``index``, ``item``, ``label`` and the original ``cause``."""

    def __init__(self, index: int, item: Any, cause: BaseException, label: str | None = None):
        self.index = index
        self.item = item
        self.cause = cause
        self.label = label if label is not None else _short_repr(item)
        super().__init__(f"task {index} ({self.label}) failed: {type(cause).__name__}: {_first_line(cause)}")


def _short_repr(item: Any, limit: int = 100) -> str:
    text = repr(item)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else ""


def _labels(items: Sequence[Any], names: Names) -> list[str]:
    if names is None:
        return [_short_repr(it) for it in items]
    if callable(names):
        return [str(names(it)) for it in items]
    names = list(names)
    if len(names) != len(items):
        raise ValueError(f"names must have one entry per item: got {len(names)} names for {len(items)} items")
    return [str(n) for n in names]


class Executor(ABC):
    """Runs ``fn(item)`` for every item; see the module docstring."""

    kind: str = ""

    @property
    @abstractmethod
    def parallelism(self) -> int:
        """How many tasks can run at the same time (1 for local; CPUs / cpus_per_task for Ray)."""

    @abstractmethod
    def map(
        self,
        fn: Callable[[Any], Any],
        items: Sequence[Any],
        *,
        on_result: OnResult | None = None,
        names: Names = None,
    ) -> list:
        """Return ``[fn(item) for item in items]`` (input order).

        ``on_result(index, result)`` is called on the host as each task finishes, in completion
        order, so a caller can record finished tasks before the whole map is done (a killed grid
        then resumes from them). ``names`` (one string per item, or a callable item → string)
        labels tasks in error messages; the default is a shortened ``repr(item)``. The first task
        that raises stops the map (tasks not yet finished are cancelled) and is re-raised as a
        :class:`TaskError`; an exception raised by ``on_result`` propagates unchanged.
        """

    def close(self) -> None:
        """Release the backend's resources (idempotent)."""

    def describe(self) -> dict:
        """A JSON-able description of the backend, for a study's config.json."""
        return {"kind": self.kind, "parallelism": self.parallelism}

    def __enter__(self) -> "Executor":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class LocalExecutor(Executor):
    """Cells in sequence, in this process."""

    kind = "local"

    @property
    def parallelism(self) -> int:
        return 1

    def map(self, fn, items, *, on_result=None, names=None) -> list:
        items = list(items)
        labels = _labels(items, names)
        results = []
        for i, item in enumerate(items):
            try:
                result = fn(item)
            except Exception as e:
                raise TaskError(i, item, e, labels[i]) from e
            results.append(result)
            if on_result is not None:
                on_result(i, result)
        return results


def _split_host_port(address: str) -> tuple[str, int] | None:
    """``"host:port"`` or ``"ray://host:port"`` → (host, port); None for other forms."""
    rest = address.split("://", 1)[1] if "://" in address else address
    host, sep, port = rest.rpartition(":")
    if not sep or not host or not port.isdigit():
        return None
    return host.strip("[]"), int(port)


# An HTTP/2 client preface followed by an empty SETTINGS frame. Ray's GCS (and the Ray Client
# server) speak gRPC over plaintext HTTP/2, which answers with a SETTINGS frame of its own; a
# closed port, a dead host or another kind of server does not.
_H2_PREFACE = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n" + b"\x00\x00\x00\x04\x00\x00\x00\x00\x00"


def _speaks_http2(sock: socket.socket) -> bool:
    sock.sendall(_H2_PREFACE)
    header = b""
    while len(header) < 9:
        chunk = sock.recv(9 - len(header))
        if not chunk:
            return False
        header += chunk
    return header[3] == 0x4  # frame type SETTINGS


def _unreachable(address: str, why: str) -> ValueError:
    return ValueError(
        f"--ray-address {address}: no Ray cluster reachable there ({why}); start one with "
        f"'ray start --head' or omit --ray-address to start a local Ray instance"
    )


def _check_reachable(address: str, timeout: float) -> str:
    """Fail fast (ValueError) unless ``address`` answers like a Ray cluster; return its host:port.

    ``ray.init`` retries an unreachable GCS address for a long time, logging as it goes. A TCP
    connect plus an HTTP/2 handshake, each bounded by ``timeout`` seconds, answers first.
    ``"auto"`` is resolved the way Ray resolves it (RAY_ADDRESS, then the latest local cluster).
    """
    resolved = address
    if address == "auto":
        from ray._private import services

        try:
            resolved = services.canonicalize_bootstrap_address_or_die("auto")
        except (ConnectionError, ValueError) as e:
            raise _unreachable(address, _first_line(e)) from None
    hp = _split_host_port(resolved)
    if hp is None:
        raise ValueError(
            f"--ray-address {address}: expected HOST:PORT (the head node's GCS address), "
            f"ray://HOST:PORT or auto"
        )
    try:
        with socket.create_connection(hp, timeout=timeout) as sock:
            sock.settimeout(timeout)
            # A cluster with TLS (RAY_USE_TLS=1) does not answer a plaintext handshake.
            if os.environ.get("RAY_USE_TLS", "0") in ("0", "") and not _speaks_http2(sock):
                raise _unreachable(address, f"{resolved} is not a Ray (gRPC) server")
    except TimeoutError:
        raise _unreachable(address, f"{resolved}: no answer within {timeout:g} s") from None
    except OSError as e:
        raise _unreachable(address, f"{resolved}: {e.strerror or type(e).__name__}") from None
    return resolved


class RayExecutor(Executor):
    """Each task is a Ray task.

    Args:
        address: None → start a private local Ray instance (``num_cpus`` CPUs, no dashboard,
            worker output not forwarded) and shut it down on close; ``"host:port"``, ``"auto"`` or
            ``"ray://host:port"`` → join that cluster (close disconnects; the cluster keeps running).
        connect_timeout: seconds (> 0) allowed for reaching a cluster: the TCP/HTTP2 pre-check
            and Ray's own GCS connection retries are each bounded by it.
        num_cpus: CPUs of the local instance (default: all); ignored when joining a cluster.
        cpus_per_task, gpus_per_task: Ray resources each task requests. On a GPU cluster set
            ``gpus_per_task`` (e.g. 1) so that each task gets its own device: Ray (2.5x) leaves
            every GPU of the node visible to a task that requested none, and concurrent JAX
            processes on one GPU each preallocate 75 % of its memory.
        max_retries: how often Ray reruns a task whose *worker process died* (node lost, OOM);
            an exception raised by the task itself is never retried.

    If Ray is already initialised in this process (e.g. by a caller), that connection is used and
    left open on close. Attribute ``start_seconds``: time taken to start or join Ray.
    """

    kind = "ray"

    def __init__(
        self,
        address: str | None = None,
        *,
        connect_timeout: float = 10.0,
        num_cpus: int | None = None,
        cpus_per_task: float = 1.0,
        gpus_per_task: float = 0.0,
        max_retries: int = 1,
    ):
        if not connect_timeout > 0:
            raise ValueError(f"connect_timeout must be > 0 seconds, got {connect_timeout!r}")
        if num_cpus is not None and (isinstance(num_cpus, bool) or not isinstance(num_cpus, int) or num_cpus < 1):
            raise ValueError(f"num_cpus must be a positive integer or None, got {num_cpus!r}")
        if not cpus_per_task > 0 or not gpus_per_task >= 0:
            raise ValueError(
                f"cpus_per_task must be > 0 and gpus_per_task >= 0, got {cpus_per_task!r}, {gpus_per_task!r}"
            )
        try:
            import ray
        except ImportError:
            raise ValueError("--executor ray needs Ray: pip install 'hjb-toolkit[distributed]'") from None
        self._ray = ray
        self.address = address
        self.cpus_per_task = float(cpus_per_task)
        self.gpus_per_task = float(gpus_per_task)
        self.max_retries = int(max_retries)
        self._initialised_ray = False  # close() undoes only a ray.init made here
        self._closed = False
        t0 = time.perf_counter()
        if address is not None:
            # Checked even when Ray is already up, so a bad --ray-address never passes silently.
            _check_reachable(address, connect_timeout)
        if not ray.is_initialized():
            if address is None:
                self._start_local(num_cpus)
            else:
                self._connect(address, connect_timeout)
            self._initialised_ray = True
        self.start_seconds = time.perf_counter() - t0

    def _start_local(self, num_cpus: int | None) -> None:
        ray = self._ray
        # Workers of a local instance must import the same modules as this process (including
        # functions defined in test files or scripts beside it): hand them our sys.path.
        search_path = [p for p in sys.path if p and os.path.isdir(p)]
        ray.init(
            address="local",  # never silently join a cluster named by RAY_ADDRESS
            num_cpus=num_cpus,
            include_dashboard=False,
            log_to_driver=False,
            logging_level=logging.ERROR,
            job_config=ray.job_config.JobConfig(code_search_path=search_path),
        )

    def _connect(self, address: str, connect_timeout: float) -> None:
        ray = self._ray
        # ray.init retries the GCS about once a second for ~20 s by default (e.g. when the token is
        # refused); bound that by the same budget. Ray reads this variable in this process only.
        wait_var = "RAY_gcs_server_port_wait_time_s"
        saved = os.environ.get(wait_var)
        if saved is None:
            os.environ[wait_var] = str(max(1, math.ceil(connect_timeout)))
        try:
            # "auto" goes to Ray unresolved: Ray then also picks up the local cluster's auth token.
            ray.init(address=address, log_to_driver=False, logging_level=logging.ERROR)
        except (ConnectionError, RuntimeError, ValueError, TimeoutError) as e:
            hint = ""
            if "RAY_AUTH_MODE" not in os.environ:
                hint = " (a cluster with token authentication, Ray's default, needs RAY_AUTH_MODE=token)"
            raise ValueError(f"--ray-address {address}: cannot connect to Ray: {_first_line(e)}{hint}") from None
        finally:
            if saved is None:
                os.environ.pop(wait_var, None)

    @property
    def parallelism(self) -> int:
        resources = self._ray.cluster_resources()
        slots = resources.get("CPU", 1.0) / self.cpus_per_task
        if self.gpus_per_task > 0:
            slots = min(slots, resources.get("GPU", 0.0) / self.gpus_per_task)
        return max(1, int(slots))

    def describe(self) -> dict:
        return {
            "kind": self.kind,
            "address": self.address,
            "parallelism": self.parallelism,
            "cpus_per_task": self.cpus_per_task,
            "gpus_per_task": self.gpus_per_task,
        }

    def map(self, fn, items, *, on_result=None, names=None) -> list:
        ray = self._ray
        if self._closed:
            raise RuntimeError("this RayExecutor is closed")
        items = list(items)
        labels = _labels(items, names)
        remote = ray.remote(
            num_cpus=self.cpus_per_task,
            num_gpus=self.gpus_per_task,
            max_retries=self.max_retries,
            retry_exceptions=False,
        )(fn)
        refs = [remote.remote(item) for item in items]
        index_of = {ref: i for i, ref in enumerate(refs)}
        results: list = [None] * len(items)
        pending = list(refs)
        try:
            while pending:
                done, pending = ray.wait(pending, num_returns=1)
                for ref in done:
                    i = index_of[ref]
                    try:
                        results[i] = ray.get(ref)
                    except ray.exceptions.RayTaskError as e:
                        cause = e.cause if isinstance(e.cause, BaseException) else e
                        raise TaskError(i, items[i], cause, labels[i]) from cause
                    except ray.exceptions.RayError as e:  # worker died, object lost, ...
                        raise TaskError(i, items[i], e, labels[i]) from e
                    if on_result is not None:
                        on_result(i, results[i])
        except BaseException:
            for ref in pending:
                ray.cancel(ref)
            raise
        return results

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self._initialised_ray and self._ray.is_initialized():
            self._ray.shutdown()


def resolve_executor(executor: "Executor | None") -> "Executor":
    """The executor a study's ``run`` was given (the study contract, `studies.runtime.contract`):
    an :class:`Executor` as it is (its owner closes it), None → a :class:`LocalExecutor`. A name
    is refused: build the backend with :func:`make_executor` (``make_executor("ray",
    address=...)``), so that its settings travel with it rather than beside it."""
    if executor is None:
        return LocalExecutor()
    if not isinstance(executor, Executor):
        raise TypeError(f"executor must be a studies.runtime.executor.Executor (make_executor('local' or 'ray', "
                        f"address=...)) or None, got {executor!r}")
    return executor


def make_executor(
    kind: str = "local",
    *,
    address: str | None = None,
    connect_timeout: float = 10.0,
    num_cpus: int | None = None,
    **options,
) -> Executor:
    """Build the executor named ``kind`` (``"local"`` or ``"ray"``).

    ``address``, ``connect_timeout``, ``num_cpus`` and ``options`` (``cpus_per_task``,
    ``gpus_per_task``, ``max_retries``) go to :class:`RayExecutor`. An address with the local kind
    is an error rather than silently ignored.
    """
    if kind not in KINDS:
        raise ValueError(f"unknown executor {kind!r}; valid executors: {', '.join(KINDS)}")
    if kind == "local":
        if address is not None:
            raise ValueError("--ray-address needs --executor ray")
        if options:
            raise ValueError(f"options {sorted(options)} apply to --executor ray only")
        return LocalExecutor()
    return RayExecutor(address, connect_timeout=connect_timeout, num_cpus=num_cpus, **options)


__all__ = ["KINDS", "TaskError", "Executor", "LocalExecutor", "RayExecutor", "make_executor", "resolve_executor"]
