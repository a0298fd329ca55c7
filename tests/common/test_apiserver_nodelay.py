""":class:`tod_common.apiserver.ApiServer` accepts connections with TCP_NODELAY (issue 9: REST latency).

asyncio sets TCP_NODELAY only on sockets whose ``proto`` says TCP; the server's socket was made with proto 0, so
every connection kept Nagle's algorithm and a small response (uvicorn writes the headers and the body apart)
waited for the client's delayed ACK: 44 ms a request on Linux, also unloaded (1.2 ms with it). The test finds
the server side of a real connection among this process's sockets and reads the option off it.
"""

from __future__ import annotations

import os
import socket
from typing import Any

from tod_common.apiserver import ApiServer


async def _app(scope: dict[str, Any], receive: Any, send: Any) -> None:
    if scope["type"] == "lifespan":
        while (await receive())["type"] != "lifespan.shutdown":
            await send({"type": "lifespan.startup.complete"})
        await send({"type": "lifespan.shutdown.complete"})
        return
    await send({"type": "http.response.start", "status": 200, "headers": [(b"content-type", b"text/plain"),
                                                                    (b"content-length", b"2")]})
    await send({"type": "http.response.body", "body": b"ok"})


def _server_side(peer: tuple[str, int]) -> socket.socket | None:
    """This process's socket whose peer is ``peer`` (the server end of the client's connection)."""
    for name in os.listdir("/proc/self/fd"):
        try:
            if not os.readlink(f"/proc/self/fd/{name}").startswith("socket:"):
                continue
            s = socket.socket(fileno=os.dup(int(name)))
        except OSError:
            continue
        try:
            if s.type == socket.SOCK_STREAM and s.getpeername() == peer:
                return s
        except OSError:
            pass
        s.close()
    return None


def test_accepted_connections_have_tcp_nodelay() -> None:
    with ApiServer(_app) as api, socket.create_connection(("127.0.0.1", api.port), timeout=5.0) as client:
        client.sendall(b"GET / HTTP/1.1\r\nHost: x\r\n\r\n")
        got = b""
        while not got.endswith(b"ok"):
            chunk = client.recv(4096)
            assert chunk, got
            got += chunk
        assert got.startswith(b"HTTP/1.1 200")  # the connection is accepted and still open (keep-alive)
        server_end = _server_side(client.getsockname())
        assert server_end is not None
        try:
            assert server_end.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY) != 0
        finally:
            server_end.close()
