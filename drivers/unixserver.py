"""The server side of a Unix stream socket: one accept loop, with its bounds, for every server.

Used by the station's control socket (:mod:`station.control`) and by the
simulators' sockets (the Digitizer/Ciclop camera, the NextEngine USB relay).

Why here, in ``drivers``: it is the one layer both ends may import. The
core has no threads; the simulators are the far end of the drivers' bytes
and must not import the station; the station imports drivers. This module
carries no device's bytes (no codec, nothing a golden-byte test checks): it
only accepts connections and hands each socket to the server's ``serve``.

* :class:`UnixServer`: binds under a temporary name and renames it into
  place (a client never connects to a socket that is not listening yet),
  optionally with a mode and group and refusing a path a live server owns;
  accepts in one thread, blocked in ``accept()`` (no polling: :meth:`stop`
  shuts the listener down, which wakes it); serves each connection on a
  :class:`WorkerPool`; with ``request_timeout_s``, a :class:`Deadlines` cuts
  off a connection still sending its request then.
* :class:`WorkerPool`: at most ``workers`` connections served at once; one
  beyond that is handed to ``busy`` by the accepting thread and closed (no
  thread, no queue).
* :class:`Deadlines`: one thread that shuts down any connection still in its
  request phase ``timeout_s`` after it began (idle, half-sent, or dripping a
  byte at a time). A connection being answered (a ``scan --wait``) is not timed.
"""

from __future__ import annotations

import contextlib
import functools
import grp
import heapq
import itertools
import logging
import os
import socket
import threading
import time
from collections.abc import Callable
from pathlib import Path

logger = logging.getLogger(__name__)

#: Longest path a Unix socket can be bound to (``sun_path`` less its NUL).
MAX_SOCKET_PATH_BYTES = 107
#: Numbers the temporary names of this process's binds.
_BINDS = itertools.count(1)


class SocketInUseError(OSError):
    """Another server answers on the socket path."""


class Deadlines:
    """Shuts down sockets whose request phase outlived its deadline (one thread for all).

    Parameters
    ----------
    name : str
        Thread name.
    clock : callable, optional
        Monotonic seconds.
    """

    def __init__(self, name: str, clock: Callable[[], float] = time.monotonic) -> None:
        self._clock = clock
        self._lock = threading.Condition()
        self._heap: list[tuple[float, int, socket.socket]] = []
        self._armed: dict[int, int] = {}  # id(sock) -> entry number still in force
        self._count = itertools.count()
        self._closing = False
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def arm(self, sock: socket.socket, timeout_s: float) -> None:
        """Shut ``sock`` down unless :meth:`disarm` is called within ``timeout_s``."""
        with self._lock:
            n = next(self._count)
            self._armed[id(sock)] = n
            heapq.heappush(self._heap, (self._clock() + timeout_s, n, sock))
            self._lock.notify()

    def disarm(self, sock: socket.socket) -> None:
        with self._lock:
            self._armed.pop(id(sock), None)

    def close(self) -> None:
        with self._lock:
            self._closing = True
            self._lock.notify()
        self._thread.join(timeout=2.0)

    def _run(self) -> None:
        with self._lock:
            while not self._closing:
                now = self._clock()
                while self._heap and self._heap[0][0] <= now:
                    _, n, sock = heapq.heappop(self._heap)
                    if self._armed.get(id(sock)) == n:
                        del self._armed[id(sock)]
                        with contextlib.suppress(OSError):
                            sock.shutdown(socket.SHUT_RDWR)  # the handler's read ends; it closes
                while self._heap and self._heap[0][1] != self._armed.get(id(self._heap[0][2])):
                    heapq.heappop(self._heap)  # disarmed entries
                wait_s = (self._heap[0][0] - now) if self._heap else None
                self._lock.wait(timeout=wait_s)


class WorkerPool:
    """At most ``workers`` pieces of work running at once, each on its own daemon thread.

    A thread per connection, bounded, rather than an executor: its threads are
    daemon threads, so a handler blocked on a silent peer never holds up the
    interpreter's exit, and nothing waits in a queue.

    Parameters
    ----------
    workers : int
    name : str
        Prefix of the threads' names.
    """

    def __init__(self, workers: int, name: str) -> None:
        if workers < 1:
            raise ValueError(f"workers must be at least 1, not {workers}")
        self.workers = workers
        self.name = name
        self._slots = threading.BoundedSemaphore(workers)
        self._count = itertools.count(1)
        self._closed = False

    def submit(self, work: Callable[[], None]) -> bool:
        """Run ``work`` on a new thread if a slot is free; False (and nothing run) when all are busy."""
        if self._closed or not self._slots.acquire(blocking=False):
            return False

        def run() -> None:
            try:
                work()
            except Exception:  # a handler's bug must not leak its slot
                logger.exception("connection handler failed")
            finally:
                self._slots.release()

        thread = threading.Thread(target=run, name=f"{self.name}-{next(self._count)}", daemon=True)
        try:
            thread.start()
        except RuntimeError:  # no more threads: as busy
            self._slots.release()
            return False
        return True

    def close(self) -> None:
        """Take no more work (what runs finishes on its own)."""
        self._closed = True


#: ``serve(conn)``: answers one connection; the server closes it afterwards.
Serve = Callable[[socket.socket], None]


class UnixServer:
    """Accept connections at ``path`` and serve each with ``serve`` on a bounded pool.

    Parameters
    ----------
    path : path
    serve : Serve
    name : str
        Names the threads (``name``, ``name-conn-N``, ``name-deadlines``).
    backlog : int
        ``listen()`` backlog: connections the kernel queues before accepting.
    workers : int
        Connections served at once; one more is passed to ``busy`` and closed.
    busy : callable, optional
        ``busy(conn)``: what a connection beyond ``workers`` is told (from the
        accepting thread: it must not block; the socket is non-blocking).
    request_timeout_s : float, optional
        A connection not done with its request by then is shut down; ``serve``
        calls :meth:`request_read` once it has the whole request. Also the
        socket's timeout (bounds a send to a client that stopped reading).
    mode : int, optional
        The socket file's mode (set by umask before bind, so never wider).
    group : str
        Group to give the socket file ("" leaves it).
    in_use : callable, optional
        ``in_use(path) -> bool`` for a socket file already at ``path``: True,
        a live server owns it and :meth:`start` raises :class:`SocketInUseError`;
        False, it is stale and replaced. Without it any old file is replaced.
    drop_connections_on_stop : bool
        :meth:`stop` shuts down connections still being served (a simulator);
        False lets them finish on their own (the control socket, whose
        waiting clients are told why their scan ended after it stops).
    """

    def __init__(self, path: str | Path, serve: Serve, *, name: str, backlog: int, workers: int,
                 busy: Callable[[socket.socket], None] | None = None,
                 request_timeout_s: float | None = None, mode: int | None = None, group: str = "",
                 in_use: Callable[[Path], bool] | None = None,
                 drop_connections_on_stop: bool = True) -> None:
        self.path = Path(path)
        self.serve = serve
        self.name = name
        self.backlog = backlog
        self.workers = workers
        self.busy = busy
        self.request_timeout_s = request_timeout_s
        self.mode = mode
        self.group = group
        self.in_use = in_use
        self.drop_connections_on_stop = drop_connections_on_stop
        self._listener: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._pool: WorkerPool | None = None
        self._deadlines: Deadlines | None = None
        self._stopping = threading.Event()
        self._live: set[socket.socket] = set()
        self._live_lock = threading.Lock()

    def start(self) -> None:
        """Bind, listen and start accepting.

        Raises
        ------
        SocketInUseError
            ``in_use`` says a live server owns ``path``.
        OSError
            The socket cannot be bound.
        """
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if (self.path.exists() or self.path.is_symlink()) and self.in_use is not None \
                and self.in_use(self.path):
            raise SocketInUseError(f"{self.path}: another server is already listening")
        self._listener = self._bind()
        self._pool = WorkerPool(self.workers, f"{self.name}-conn")
        if self.request_timeout_s is not None:
            self._deadlines = Deadlines(f"{self.name}-deadlines")
        self._thread = threading.Thread(target=self._accept, name=self.name, daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop accepting, remove the socket file (idempotent)."""
        self._stopping.set()
        listener, self._listener = self._listener, None
        if listener is not None:
            with contextlib.suppress(OSError):
                listener.shutdown(socket.SHUT_RDWR)  # wakes the thread blocked in accept()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        if listener is not None:
            listener.close()
            with contextlib.suppress(FileNotFoundError):
                self.path.unlink()
        if self._pool is not None:
            self._pool.close()
        if self._deadlines is not None:
            self._deadlines.close()
        if self.drop_connections_on_stop:
            with self._live_lock:
                live = list(self._live)
            for conn in live:
                with contextlib.suppress(OSError):
                    conn.shutdown(socket.SHUT_RDWR)  # its handler's read ends; it returns

    def request_read(self, conn: socket.socket) -> None:
        """``serve`` has the whole request: its deadline no longer applies."""
        if self._deadlines is not None:
            self._deadlines.disarm(conn)

    def _bind(self) -> socket.socket:
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM | socket.SOCK_CLOEXEC)
        # Bound under a temporary name and renamed: a waiting client never meets a
        # socket that does not listen yet, and a stale one is replaced in one step.
        tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}.{next(_BINDS)}")
        target = tmp if len(os.fsencode(tmp)) <= MAX_SOCKET_PATH_BYTES else self.path
        with contextlib.suppress(FileNotFoundError):
            target.unlink()
        try:
            if self.mode is None:
                sock.bind(str(target))
            else:
                old_umask = os.umask(0o777 & ~self.mode)
                try:
                    sock.bind(str(target))
                finally:
                    os.umask(old_umask)
                os.chmod(target, self.mode)
            if self.group:
                try:
                    os.chown(target, -1, grp.getgrnam(self.group).gr_gid)
                except (KeyError, PermissionError) as exc:
                    logger.warning("cannot give %s to group %s: %s", self.path, self.group, exc)
            sock.listen(self.backlog)
            if target != self.path:
                os.replace(target, self.path)
        except BaseException:
            sock.close()
            with contextlib.suppress(FileNotFoundError):
                target.unlink()
            raise
        return sock

    def _accept(self) -> None:
        listener = self._listener
        assert listener is not None and self._pool is not None
        while not self._stopping.is_set():
            try:
                conn, _ = listener.accept()
            except OSError:
                return  # shut down by stop()
            if self.request_timeout_s is not None:
                conn.settimeout(self.request_timeout_s)
                assert self._deadlines is not None
                self._deadlines.arm(conn, self.request_timeout_s)
            with self._live_lock:  # before its thread runs, so stop() sees every connection
                self._live.add(conn)
            if not self._pool.submit(functools.partial(self._serve, conn)):
                self._refuse(conn)

    def _refuse(self, conn: socket.socket) -> None:
        self._forget(conn)
        with conn:
            if self.busy is None:
                logger.warning("%s: more than %d connections at once: one closed", self.name,
                               self.workers)
                return
            conn.setblocking(False)
            with contextlib.suppress(OSError):
                self.busy(conn)

    def _serve(self, conn: socket.socket) -> None:
        try:
            with conn:
                self.serve(conn)
        finally:
            self._forget(conn)

    def _forget(self, conn: socket.socket) -> None:
        self.request_read(conn)
        with self._live_lock:
            self._live.discard(conn)
