"""An in-memory stand-in for a ``zenoh.Session``, for tests of a node's wiring without a router.

Covers what the nodes use of a session for pub/sub: ``declare_publisher(key, **qos)`` -> ``.put(payload)``,
``declare_subscriber(keyexpr, callback)``, ``put(key, payload)``, ``undeclare()``. Delivery is synchronous,
on the putting thread (as a zenoh callback runs on a zenoh thread: the callback must be short anyway).
Key expressions match as in zenoh: ``*`` is one chunk, ``**`` any number of chunks (also none). QoS
arguments are accepted and ignored. Every put is also kept in :attr:`MemBus.log` as ``(key, bytes)``.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any

__all__ = ["MemBus", "key_matches"]


def key_matches(expr: str, key: str) -> bool:
    """Whether the concrete ``key`` matches the key expression ``expr`` (``*``, ``**``)."""
    return _match(expr.split("/"), key.split("/"))


def _match(e: list[str], k: list[str]) -> bool:
    if not e:
        return not k
    if e[0] == "**":
        return any(_match(e[1:], k[i:]) for i in range(len(k) + 1))
    return bool(k) and (e[0] == "*" or e[0] == k[0]) and _match(e[1:], k[1:])


class _Payload:
    def __init__(self, data: bytes) -> None:
        self._data = data

    def to_bytes(self) -> bytes:
        return self._data

    def to_string(self) -> str:
        return self._data.decode()


class Sample:
    """What a subscriber callback receives: ``key_expr`` and ``payload.to_bytes()``."""

    def __init__(self, key: str, data: bytes) -> None:
        self.key_expr = key
        self.payload = _Payload(data)


class _Subscriber:
    def __init__(self, bus: MemBus, expr: str, callback: Callable[[Sample], Any]) -> None:
        self.bus, self.expr, self.callback = bus, expr, callback

    def undeclare(self) -> None:
        self.bus._drop(self)


class _Publisher:
    def __init__(self, bus: MemBus, key: str) -> None:
        self.bus, self.key = bus, key

    def put(self, payload: bytes | bytearray | str) -> None:
        self.bus.put(self.key, payload)

    def undeclare(self) -> None:
        pass


class MemBus:
    """One in-process bus; pass it where a node expects its zenoh session."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._subs: list[_Subscriber] = []
        self.log: list[tuple[str, bytes]] = []

    def declare_subscriber(self, expr: str, callback: Callable[[Sample], Any], **_: Any) -> _Subscriber:
        sub = _Subscriber(self, str(expr), callback)
        with self._lock:
            self._subs.append(sub)
        return sub

    def declare_publisher(self, key: str, **_: Any) -> _Publisher:
        return _Publisher(self, str(key))

    def put(self, key: str, payload: bytes | bytearray | str, **_: Any) -> None:
        data = payload.encode() if isinstance(payload, str) else bytes(payload)
        with self._lock:
            self.log.append((str(key), data))
            targets = [s for s in self._subs if key_matches(s.expr, str(key))]
        for sub in targets:
            sub.callback(Sample(str(key), data))

    def published(self, key: str) -> list[bytes]:
        """The payloads put on ``key`` so far."""
        with self._lock:
            return [d for k, d in self.log if k == key]

    def _drop(self, sub: _Subscriber) -> None:
        with self._lock:
            if sub in self._subs:
                self._subs.remove(sub)
