"""Batch execution on a Ray cluster (optional extra ``ray``): same job function as the local process pool."""

from __future__ import annotations

import contextlib
import logging
import os
import re
import socket
import sys
import threading
from collections.abc import Callable, Sequence

from hw.errors import SaaError

__all__ = ["RAY_CONNECT_TIMEOUT_S", "RayUnavailable", "connect_ray", "require_ray", "run_on_ray"]

# ray.init on an address where no cluster answers retries for minutes (20 GCS attempts of about 35 s each in Ray 2.x)
RAY_CONNECT_TIMEOUT_S = 20.0


class RayUnavailable(SaaError):
    """Ray is not installed (pip install 'saa[ray]') or the cluster cannot be reached."""


def require_ray():
    """The ``ray`` module, or :class:`RayUnavailable` saying how to install it."""
    try:
        import ray
    except ImportError as err:
        raise RayUnavailable("--ray needs Ray: pip install 'saa[ray]'") from err
    return ray


def _host_port(address: str) -> tuple[str, int]:
    """(host, port) of ``HOST[:PORT]`` (a GCS, default port 6379) or ``ray://HOST[:PORT]`` (a client server, 10001)."""
    client = address.startswith("ray://")
    rest = address[len("ray://"):] if client else address
    host, sep, port = rest.rpartition(":")
    if not sep:
        host, port = rest, str(10001 if client else 6379)
    host = host.strip("[]")  # [::1]:6379
    if not host or not port.isdigit() or not 1 <= int(port) <= 65535:
        raise RayUnavailable(f"--ray: expected 'local', 'auto', HOST:PORT or ray://HOST:PORT, got {address!r}")
    return host, int(port)


# Ray's C++ core logs in glog's form straight to file descriptor 2: "[2026-12-25 03:34:13,753 W 3046 3051] ..."
_RAY_LOG_LINE = re.compile(rb"^\[\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d+ [DIWEF] \d+ \d+\] ")


@contextlib.contextmanager
def _ray_log_lines_held():
    """While connecting, hold what is written to stderr (file descriptor 2, where Ray's C++ core writes its
    "Failed to connect to GCS ... within 5 seconds" lines). Afterwards everything held is written out, except Ray's
    own log lines when the connection failed (the one error line says why). Yields a dict; set "connected"."""
    import tempfile

    sys.stderr.flush()
    held = {"connected": True}
    saved = os.dup(2)
    with tempfile.TemporaryFile() as buf:
        os.dup2(buf.fileno(), 2)
        try:
            yield held
        finally:
            sys.stderr.flush()
            os.dup2(saved, 2)
            os.close(saved)
            buf.seek(0)
            lines = buf.read().splitlines(keepends=True)
            keep = lines if held["connected"] else [ln for ln in lines if not _RAY_LOG_LINE.match(ln)]
            if keep:
                sys.stderr.flush()
                os.write(2, b"".join(keep))


def connect_ray(address: str, timeout_s: float = RAY_CONNECT_TIMEOUT_S) -> bool:
    """Join the running Ray cluster at ``address`` ("auto", "HOST:PORT" of its GCS or "ray://HOST:PORT"), or raise
    :class:`RayUnavailable` naming the address within about ``timeout_s``.

    Nothing listening at the address fails at once (a TCP probe); an address that listens but does not answer as Ray
    fails after ``timeout_s`` (``ray.init`` itself would retry for minutes: it runs in a helper thread, which is
    left behind, blocked, when it does not return). Returns True when this call connected (the caller shuts Ray
    down), False when Ray was already initialised.
    """
    ray = require_ray()
    if ray.is_initialized():
        return False
    if address != "auto":
        host, port = _host_port(address)
        try:
            socket.create_connection((host, port), timeout=min(5.0, timeout_s)).close()
        except OSError as err:
            raise RayUnavailable(f"cannot reach Ray at {address!r}: nothing answers at {host}:{port} "
                                 f"({err.strerror or err})") from None
    outcome: dict[str, BaseException] = {}

    def join() -> None:
        try:
            ray.init(address=address, include_dashboard=False, log_to_driver=False, logging_level=logging.ERROR)
        except BaseException as err:  # handed to the calling thread
            outcome["error"] = err

    helper = threading.Thread(target=join, name="ray-connect", daemon=True)
    with _ray_log_lines_held() as held:
        helper.start()
        helper.join(timeout_s)
        held["connected"] = not helper.is_alive() and "error" not in outcome
    if helper.is_alive():
        raise RayUnavailable(f"cannot reach Ray at {address!r}: no Ray cluster answered within {timeout_s:g} s")
    if "error" in outcome:
        err = outcome["error"]
        raise RayUnavailable(f"cannot reach Ray at {address!r}: {' '.join(str(err).split())}") from err
    return True


def run_on_ray(fn: Callable[..., dict], jobs: Sequence[tuple], address: str) -> list[dict]:
    """Run ``fn(*job)`` for every job as Ray tasks.

    ``address="local"`` starts a single-machine Ray instance owned by this process (Ray 2.x's replacement for the
    removed ``local_mode``) and shuts it down afterwards; any other address joins that cluster (e.g. "auto" or
    "ray://head:10001") through :func:`connect_ray`.
    """
    ray = require_ray()
    started = False
    if address == "local" and not ray.is_initialized():
        try:
            ray.init(include_dashboard=False, log_to_driver=False, num_cpus=2)
        except Exception as err:  # Ray raises ConnectionError and friends: one clear line
            raise RayUnavailable(f"cannot start or reach Ray at {address!r}: {err}") from err
        started = True
    elif address != "local":
        started = connect_ray(address)
    try:
        remote = ray.remote(fn)
        return list(ray.get([remote.remote(*job) for job in jobs]))
    finally:
        if started:
            ray.shutdown()
