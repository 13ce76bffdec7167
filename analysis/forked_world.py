"""A simulated world in a forked process that sends what it simulates down a pipe.

Open loop the world (plant, sensors) does not depend on the estimates, so the evaluations run
it beside the estimators: ``analysis.evaluation`` (the planar joint) and
``analysis.chain_pipeline`` (the arm). The child inherits the parent's compiled kernels
(fork); it ends by sending None. ``forked_world`` is where both start it, read it and reap it.

The pipe between them is widened to PIPE_BYTES where the system allows it (Linux's
F_SETPIPE_SZ; 64 KiB otherwise): with the default, a world whose pieces are tens of kilobytes
can run at most a piece ahead of its reader, and the two processes wait on each other in turn
instead of each running at its own pace.
"""

from __future__ import annotations

import fcntl
import multiprocessing
import os
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from multiprocessing.connection import Connection

#: the pipe's capacity asked for [bytes] (Linux's default /proc/sys/fs/pipe-max-size)
PIPE_BYTES = 1 << 20


def _widen(connection: Connection) -> None:
    """Ask for PIPE_BYTES of pipe buffer (nothing where F_SETPIPE_SZ does not exist or the
    system refuses: the pipe then keeps its size, the same data pass, only later)."""
    if hasattr(fcntl, "F_SETPIPE_SZ"):
        try:
            fcntl.fcntl(connection.fileno(), fcntl.F_SETPIPE_SZ, PIPE_BYTES)
        except OSError:
            pass


def can_fork_world() -> bool:
    """Two cores, and no other Python thread that a fork could catch holding a lock."""
    return (os.cpu_count() or 1) >= 2 and threading.active_count() == 1 and (
        "fork" in multiprocessing.get_all_start_methods())


@contextmanager
def forked_world(target: Callable[..., None], args: tuple, what: str) -> Iterator[Connection]:
    """Run ``target(*args, sender)`` in a forked daemon process; yield the receiving end.

    On leaving, the pipe is closed and the child joined (killed after 10 s). Without an
    exception in the body, a child that did not exit with 0 raises RuntimeError naming
    ``what`` and its exit code.
    """
    ctx = multiprocessing.get_context("fork")
    receiver, sender = ctx.Pipe(duplex=False)
    _widen(sender)
    child = ctx.Process(target=target, args=(*args, sender), daemon=True)
    child.start()
    sender.close()
    try:
        yield receiver
    finally:
        receiver.close()
        child.join(timeout=10)
        if child.is_alive():
            child.kill()
    if child.exitcode != 0:
        raise RuntimeError(f"{what} failed (exit {child.exitcode})")
