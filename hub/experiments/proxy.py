"""A TCP proxy that degrades a link on command: delay, blackhole (drop), stall, cut. For fault tests.

There is no ``netem`` on this kernel and no external service is allowed, so a client that should suffer a
bad link connects to this proxy instead of the router: ``client -> proxy (127.0.0.1:P) -> router``.

Modes (:meth:`LinkProxy.set`), applied to both directions, to every connection:

* ``pass``: bytes forwarded as they come;
* ``delay``: each chunk delivered ``delay_ms`` after it arrived (order kept): a slow, laggy link;
* ``stall``: nothing delivered, everything held and delivered in order when the mode changes (a link whose
  packets are all lost and retransmitted by TCP until it recovers);
* ``blackhole``: bytes read and thrown away (the connection stays open): frames lost mid-stream, so the
  zenoh session on top notices garbage or silence and eventually drops the link;
* :meth:`LinkProxy.cut`: every open connection closed at once (new ones are accepted again afterwards,
  unless ``refuse_s`` says to refuse them for a while).

Threads, not asyncio: a handful of connections, and the test's own thread stays free. Run it alone with
``python -m hub.experiments.proxy --target 127.0.0.1:7447`` (prints the port it listens on; then reads
commands on stdin: ``pass``, ``delay MS``, ``stall``, ``blackhole``, ``cut [REFUSE_S]``).
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import socket
import sys
import threading
import time

__all__ = ["MODES", "LinkProxy"]

MODES = ("pass", "delay", "stall", "blackhole")
_CHUNK = 65536


class _Pipe:
    """One direction of one connection: a reader thread queues chunks, a writer thread delivers them."""

    def __init__(self, proxy: LinkProxy, src: socket.socket, dst: socket.socket) -> None:
        self.proxy, self.src, self.dst = proxy, src, dst
        self.queue: collections.deque[tuple[float, bytes]] = collections.deque()
        self.cv = threading.Condition()
        self.closed = False
        threading.Thread(target=self._read, daemon=True).start()
        threading.Thread(target=self._write, daemon=True).start()

    def _read(self) -> None:
        try:
            while not self.closed:
                data = self.src.recv(_CHUNK)
                if not data:
                    break
                mode, delay_s = self.proxy.mode, self.proxy.delay_s
                if mode == "blackhole":
                    self.proxy.dropped_bytes += len(data)
                    continue
                with self.cv:
                    self.queue.append((time.monotonic() + (delay_s if mode == "delay" else 0.0), data))
                    self.cv.notify()
        except OSError:
            pass
        self.close()

    def _write(self) -> None:
        try:
            while True:
                with self.cv:
                    while not self.closed and (not self.queue or self.proxy.mode == "stall"):
                        self.cv.wait(0.01)
                    if self.closed:
                        return
                    due, data = self.queue[0]
                wait = due - time.monotonic()
                if wait > 0:
                    time.sleep(min(wait, 0.01))
                    continue
                with self.cv:
                    self.queue.popleft()
                self.dst.sendall(data)
        except OSError:
            self.close()

    def close(self) -> None:
        self.closed = True
        for s in (self.src, self.dst):
            with contextlib.suppress(OSError):
                s.shutdown(socket.SHUT_RDWR)
            with contextlib.suppress(OSError):
                s.close()
        with self.cv:
            self.cv.notify_all()


class LinkProxy:
    """Listens on ``listen_host:listen_port`` (0 = any free port, see :attr:`port`) and forwards every
    connection to ``target`` (``host:port``). ``close()`` stops it and cuts every connection."""

    def __init__(self, target: str, listen_host: str = "127.0.0.1", listen_port: int = 0) -> None:
        host, port = target.rsplit(":", 1)
        self.target = (host, int(port))
        self.mode = "pass"
        self.delay_s = 0.0
        self.dropped_bytes = 0
        self.connections = 0
        self._refuse_until = 0.0
        self._pipes: list[_Pipe] = []
        self._lock = threading.Lock()
        self._server = socket.create_server((listen_host, listen_port))
        self.port = self._server.getsockname()[1]
        self.endpoint = f"tcp/{listen_host}:{self.port}"
        self._stop = False
        threading.Thread(target=self._accept, daemon=True).start()

    def set(self, mode: str, delay_ms: float = 0.0) -> None:
        """Switch every connection to ``mode`` (one of :data:`MODES`)."""
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        if mode == "delay" and not delay_ms > 0:
            raise ValueError("delay needs delay_ms > 0")
        self.delay_s = delay_ms / 1e3
        self.mode = mode

    def cut(self, refuse_s: float = 0.0) -> None:
        """Close every open connection now; refuse new ones for ``refuse_s``."""
        self._refuse_until = time.monotonic() + refuse_s
        with self._lock:
            pipes, self._pipes = self._pipes, []
        for p in pipes:
            p.close()

    def _accept(self) -> None:
        while not self._stop:
            try:
                client, _ = self._server.accept()
            except OSError:
                return
            if time.monotonic() < self._refuse_until:
                client.close()
                continue
            try:
                upstream = socket.create_connection(self.target, timeout=2.0)
                upstream.settimeout(None)
            except OSError:
                client.close()
                continue
            for s in (client, upstream):
                s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self.connections += 1
            with self._lock:
                self._pipes += [_Pipe(self, client, upstream), _Pipe(self, upstream, client)]

    def close(self) -> None:
        self._stop = True
        with contextlib.suppress(OSError):
            self._server.close()
        self.cut()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m hub.experiments.proxy", description=__doc__.split("\n\n")[0])
    p.add_argument("--target", required=True, help="host:port of the router")
    p.add_argument("--port", type=int, default=0, help="port to listen on (default any free)")
    args = p.parse_args(argv)
    proxy = LinkProxy(args.target, listen_port=args.port)
    print(f"proxy: listening on {proxy.endpoint} -> {args.target}", flush=True)
    try:
        for line in sys.stdin:
            words = line.split()
            try:
                if not words:
                    continue
                if words[0] == "cut":
                    proxy.cut(float(words[1]) if len(words) > 1 else 0.0)
                else:
                    proxy.set(words[0], float(words[1]) if len(words) > 1 else 0.0)
                print(f"proxy: {' '.join(words)}", flush=True)
            except (ValueError, IndexError) as exc:
                print(f"proxy: {exc}", flush=True)
    finally:
        proxy.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
