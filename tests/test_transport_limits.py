"""Zenoh's own receive limits (revisor.transport): an oversized message is dropped by zenoh before any Python
code sees it, the link survives, and no session maps another's shared memory.

Over a real hub process (the router, frame-sized cap) and two client sessions of this process: a small
message, a 200 kB one (fragmented) and a 1.2 MB one (above a client's 1.06 MiB cap) go to a plain client;
the 1.2 MB one reaches a frame-sized client (the dashboard's), a 9 MB one reaches nobody (the router drops
it), and traffic sent after the drops still arrives.
"""

from __future__ import annotations

import json
import threading
import time

import zenoh

from revisor.transport import (
    RX_MAX_FRAME_MESSAGE_BYTES,
    RX_MAX_MESSAGE_BYTES,
    client_config,
    router_config,
)


def test_configs_carry_the_caps_and_no_shared_memory():
    for cfg, cap in ((client_config("tcp/127.0.0.1:7447"), RX_MAX_MESSAGE_BYTES),
                     (client_config("tcp/127.0.0.1:7447", max_message_bytes=RX_MAX_FRAME_MESSAGE_BYTES),
                      RX_MAX_FRAME_MESSAGE_BYTES),
                     (router_config("tcp/127.0.0.1:0"), RX_MAX_FRAME_MESSAGE_BYTES)):
        transport = json.loads(str(cfg))["transport"]
        assert transport["link"]["rx"]["max_message_size"] == cap
        assert transport["shared_memory"]["enabled"] is False
    assert 1 << 20 < RX_MAX_MESSAGE_BYTES < 1_200_000  # the JSON decoders' 1 MiB fits, the fuzz's 1.2 MB not


def test_the_secure_config_files_carry_the_same_limits(tmp_path):
    from hub.security import router_config_dict, write_client_config

    path = write_client_config(tmp_path / "worker.json5", ["tcp/127.0.0.1:7447"], "worker", "pw")
    transport = json.loads(str(zenoh.Config.from_file(str(path))))["transport"]
    assert transport["link"]["rx"]["max_message_size"] == RX_MAX_MESSAGE_BYTES
    assert transport["shared_memory"]["enabled"] is False
    assert transport["link"]["tx"]["lease"] == 2000
    router = router_config_dict(["tcp/127.0.0.1:0"], None, {"enabled": False})["transport"]
    assert router["link"]["rx"]["max_message_size"] == RX_MAX_FRAME_MESSAGE_BYTES
    assert router["shared_memory"]["enabled"] is False


class _Sizes:
    def __init__(self) -> None:
        self.sizes: list[int] = []
        self.lock = threading.Lock()

    def __call__(self, sample: zenoh.Sample) -> None:
        with self.lock:
            self.sizes.append(len(sample.payload))


def test_an_oversized_message_is_dropped_by_zenoh_and_the_link_survives(hub: str):
    plain, frames = _Sizes(), _Sizes()
    sessions = [zenoh.open(client_config(hub)),
                zenoh.open(client_config(hub, max_message_bytes=RX_MAX_FRAME_MESSAGE_BYTES))]
    # A sender with zenoh's shared memory on, as a hostile one on the host might run: the receivers'
    # settings must hold against it.
    cfg = client_config(hub)
    cfg.insert_json5("transport/shared_memory/enabled", "true")
    sender = zenoh.open(cfg)
    try:
        subs = [sessions[0].declare_subscriber("revisor/test/limits", plain),
                sessions[1].declare_subscriber("revisor/test/limits", frames)]
        time.sleep(0.3)
        for size in (100, 200_000, 1_200_000, 9_000_000, 101):
            sender.put("revisor/test/limits", bytes(size))
            time.sleep(0.05)
        deadline = time.monotonic() + 3.0
        while time.monotonic() < deadline and not (101 in plain.sizes and 101 in frames.sizes):
            time.sleep(0.05)
        assert plain.sizes == [100, 200_000, 101]
        assert frames.sizes == [100, 200_000, 1_200_000, 101]
        del subs
    finally:
        sender.close()
        for s in sessions:
            s.close()
