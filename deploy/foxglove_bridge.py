"""Both names of the Foxglove WebSocket protocol on one port, for every viewer.

foxglove-sdk's server (0.30) speaks the protocol under the name `foxglove.sdk.v1` only and answers
a client that asks for `foxglove.websocket.v1` with HTTP 400 ("Missing expected
sec-websocket-protocol header"). The two names are one protocol (the same messages, framing and
operations); viewers built on `@foxglove/ws-protocol` 0.7 ask for the older name only, such as
Lichtblick before its December 2025 releases (measured with Lichtblick 1.10.8). A user who opens
the live view in one of them gets "Check that the WebSocket server ... supports protocol version
foxglove.websocket.v1" and nothing else.

`SubprotocolBridge` listens on the public address, accepts a client asking for either name and
answers with the name it asked for, and relays each client's frames, text and binary as they are,
both ways, to the sdk's server on a loopback port of its own (one upstream connection per client:
subscriptions, advertisements and backpressure stay the sdk's). A client asking for neither name
is refused with HTTP 400, as the sdk's server does. The bridge runs its own asyncio loop on one
daemon thread; nothing here touches the swarm.
"""

from __future__ import annotations

import asyncio
import logging
import threading
from typing import Final

from websockets.asyncio.client import connect
from websockets.asyncio.connection import Connection
from websockets.asyncio.server import Server, ServerConnection, serve
from websockets.exceptions import ConnectionClosed, InvalidHandshake
from websockets.typing import Subprotocol

__all__ = ["SUBPROTOCOLS", "SubprotocolBridge"]

log = logging.getLogger(__name__)

SDK: Final = Subprotocol("foxglove.sdk.v1")
OLD: Final = Subprotocol("foxglove.websocket.v1")
SUBPROTOCOLS: Final = (SDK, OLD)
START_TIMEOUT_S: Final = 10.0


class SubprotocolBridge:
    """Accept either protocol name on `host`:`port` (0: any free port, see `port`) and relay
    each client to the sdk's server at ws://127.0.0.1:`upstream_port`."""

    def __init__(self, *, host: str, port: int, upstream_port: int) -> None:
        self._upstream = f"ws://127.0.0.1:{upstream_port}"
        self._loop = asyncio.new_event_loop()
        self._server: Server | None = None
        self.relayed = 0  # client connections relayed so far
        self.failed = 0  # client connections whose upstream could not be opened
        started = threading.Event()
        errors: list[BaseException] = []

        def run() -> None:
            asyncio.set_event_loop(self._loop)
            try:
                self._server = self._loop.run_until_complete(self._listen(host, port))
            except BaseException as exc:  # handed to the constructor's thread
                errors.append(exc)
                started.set()
                return
            started.set()
            self._loop.run_forever()

        self._thread = threading.Thread(target=run, name="foxglove-bridge", daemon=True)
        self._thread.start()
        if not started.wait(START_TIMEOUT_S):
            raise TimeoutError(f"the Foxglove bridge did not listen on {host}:{port}")
        if errors:
            self._thread.join()
            self._loop.close()
            raise errors[0]

    @property
    def port(self) -> int:
        assert self._server is not None
        return int(self._server.sockets[0].getsockname()[1])

    async def _listen(self, host: str, port: int) -> Server:
        return await serve(
            self._relay,
            host,
            port,
            subprotocols=list(SUBPROTOCOLS),
            compression=None,  # the sdk's server offers none either; scenes are small
            max_size=None,
        )

    async def _relay(self, client: ServerConnection) -> None:
        try:
            async with connect(
                self._upstream, subprotocols=[SDK], compression=None, max_size=None
            ) as upstream:
                self.relayed += 1
                pumps = {
                    asyncio.ensure_future(_pump(client, upstream)),
                    asyncio.ensure_future(_pump(upstream, client)),
                }
                _, pending = await asyncio.wait(pumps, return_when=asyncio.FIRST_COMPLETED)
                for task in pending:
                    task.cancel()
                await asyncio.gather(*pending, return_exceptions=True)
        except (OSError, InvalidHandshake, TimeoutError) as exc:
            self.failed += 1
            log.warning("live view: could not reach the Foxglove server for a client: %s", exc)
            await client.close(1011, "upstream unavailable")

    def close(self) -> None:
        """Stop listening, close every relayed connection, end the thread."""
        if not self._thread.is_alive():
            return

        async def stop() -> None:
            if self._server is not None:
                self._server.close()
                await self._server.wait_closed()

        asyncio.run_coroutine_threadsafe(stop(), self._loop).result(START_TIMEOUT_S)
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(START_TIMEOUT_S)
        self._loop.close()


async def _pump(src: Connection, dst: Connection) -> None:
    """Send each frame of `src` to `dst` as it is (text stays text, binary binary) until either
    side closes."""
    try:
        async for message in src:
            await dst.send(message)
    except ConnectionClosed:
        pass
