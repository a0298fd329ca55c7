"""The second session a service opens beside the one that subscribes to the fleet (its egress or discovery
session, ``tod_common.zenoh_io.companion_config``): where it connects, and that it reaches the first; real Zenoh."""

from __future__ import annotations

import zenoh
from helpers import wait_until

from tod_common.zenoh_io import companion_config, companion_endpoints, free_port, make_config


def test_a_second_session_connects_where_the_first_connects_or_to_the_port_it_listens_on() -> None:
    assert companion_endpoints(["tcp/zenohd:7447"], ["tcp/0.0.0.0:7448"]) == ["tcp/zenohd:7447"]
    assert companion_endpoints([], ["tcp/0.0.0.0:7448", "tls/[::]:7449", "tcp/10.0.0.5:7450"]) == [
        "tcp/127.0.0.1:7448", "tls/[::1]:7449", "tcp/10.0.0.5:7450"]


def test_a_listening_peer_and_its_companion_session_reach_each_other() -> None:
    """A peer that only listens (no router): its second session connects to it, so what it publishes there
    reaches a subscriber of the first."""
    listen = [f"tcp/0.0.0.0:{free_port()}"]
    got: list[bytes] = []
    with zenoh.open(make_config("peer", [], listen)) as first, \
            zenoh.open(companion_config("peer", [], listen)) as second:
        sub = first.declare_subscriber("tod/v/alerts", lambda s: got.append(s.payload.to_bytes()))
        assert wait_until(lambda: (second.put("tod/v/alerts", b"x"), bool(got))[1])
        sub.undeclare()
