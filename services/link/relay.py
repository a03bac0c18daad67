"""``airint link relay``: a TCP relay between the robot peers and the base router that impairs.

Every connection accepted on ``listen`` gets its own connection to ``upstream``; two pumps per
connection (robot→base "up", base→robot "down") carry chunks through ``services.link.emulator.Impairment``:

read chunk ─▶ (down? drop) ─▶ token bucket (shared by all connections, per direction)
           ─▶ release time = now + delay ± jitter + loss stall (FIFO per stream) ─▶ bounded queue
           ─▶ writer sleeps until release ─▶ (down now? drop) ─▶ write

The reader blocks on the bucket and on the bounded queue, so a throttled link pushes back into
the sender's socket buffers the way a radio modem's queue does. A stream that lost bytes during a
blackout has a hole and cannot continue; it is cut when the link comes back (or earlier by zenoh's
own lease). Connections accepted while the link is down are held, their bytes dropped.
"""
from __future__ import annotations

import asyncio
import itertools
import logging
import socket
import struct
import time

from services.link.emulator import LinkSettings, TokenBucket, load_schedule, settings_from_config
from shared.logs import setup_logging
from services.link.control import LinkControl, describe

log = logging.getLogger("link")

CHUNK_FAST = 65536       # read size on an unthrottled link
CHUNK_THROTTLED = 1024   # read size on a throttled one: a small message waits at most ~1 KiB behind bulk
QUEUE_CHUNKS = 64        # chunks between a stream's reader and writer (its share of the "radio queue")


def _abort(writer: asyncio.StreamWriter | None) -> None:
    """Close with RST (SO_LINGER 0): a cut link, not a polite FIN."""
    if writer is None or writer.is_closing():
        return
    sock = writer.get_extra_info("socket")
    try:
        if sock is not None:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
    except OSError:
        pass
    writer.transport.abort()


class Connection:
    def __init__(self, cid: int, relay: "Relay", client: asyncio.StreamWriter):
        self.cid, self.relay = cid, relay
        self.client = client
        self.upstream: asyncio.StreamWriter | None = None
        self.tainted = False       # lost bytes in a blackout: its stream has a hole
        self.opened = time.time()
        self.bytes = {"up": 0, "down": 0}
        self.tasks: list[asyncio.Task] = []
        self.closed = asyncio.Event()

    def close(self) -> None:
        _abort(self.client)
        _abort(self.upstream)
        for t in self.tasks:
            if t is not asyncio.current_task():
                t.cancel()
        self.closed.set()

    def info(self) -> dict:
        return {"id": self.cid, "peer": str(self.client.get_extra_info("peername")), "tainted": self.tainted,
                "age_s": round(time.time() - self.opened, 1), "bytes_up": self.bytes["up"],
                "bytes_down": self.bytes["down"]}


class Relay:
    def __init__(self, control: LinkControl, listen: tuple[str, int], upstream: tuple[str, int]):
        self.control, self.listen, self.upstream = control, listen, upstream
        self.conns: dict[int, Connection] = {}
        self._ids = itertools.count(1)
        s = control.settings
        self.buckets = {"up": TokenBucket(s.rate_kbit), "down": TokenBucket(s.rate_kbit)}
        self.loop: asyncio.AbstractEventLoop | None = None
        self.accepted = self.cut = 0
        control.on_change.append(self._changed_threadsafe)
        control.on_reset.append(lambda: self._call(self.reset))
        control.status_extra = self.status

    # -- hooks from the control thread
    def _call(self, fn, *args) -> None:
        if self.loop is not None:
            self.loop.call_soon_threadsafe(fn, *args)

    def _changed_threadsafe(self, old: LinkSettings, new: LinkSettings) -> None:
        self._call(self._changed, old, new)

    def _changed(self, old: LinkSettings, new: LinkSettings) -> None:
        for b in self.buckets.values():
            b.set_rate(new.rate_kbit)
        if new.up and not old.up:
            holed = [c for c in self.conns.values() if c.tainted]
            for c in holed:
                self._drop_conn(c)
            if holed:
                log.info("link back: %d connection(s) that lost bytes in the blackout cut", len(holed))

    def reset(self) -> None:
        for c in list(self.conns.values()):
            self._drop_conn(c)

    def _drop_conn(self, c: Connection) -> None:
        if self.conns.pop(c.cid, None) is not None:
            self.cut += 1
            c.close()
            self.control.impairment.forget(f"{c.cid}:up")
            self.control.impairment.forget(f"{c.cid}:down")

    def status(self) -> dict:
        return {"kind": "relay", "listen": f"{self.listen[0]}:{self.listen[1]}",
                "upstream": f"{self.upstream[0]}:{self.upstream[1]}", "accepted": self.accepted, "cut": self.cut,
                "connections": [c.info() for c in list(self.conns.values())]}

    # -- data path
    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        c = Connection(next(self._ids), self, writer)
        self.conns[c.cid] = c
        self.accepted += 1
        try:
            if not self.control.settings.up:   # a radio that is down: nobody answers, nothing is refused
                c.tainted = True
                await self._swallow(reader, c)
                return
            try:
                up_reader, c.upstream = await asyncio.wait_for(asyncio.open_connection(*self.upstream), 5.0)
            except (OSError, asyncio.TimeoutError) as e:
                log.debug("upstream %s:%d not reachable: %s", *self.upstream, e)
                return
            c.tasks = [asyncio.create_task(self._pump(c, reader, c.upstream, "up")),
                       asyncio.create_task(self._pump(c, up_reader, writer, "down"))]
            await c.closed.wait()
        finally:
            self._drop_conn(c)

    async def _swallow(self, reader: asyncio.StreamReader, c: Connection) -> None:
        while not c.closed.is_set():
            data = await reader.read(CHUNK_FAST)
            if not data:
                return
            self.control.impairment.chunk(f"{c.cid}:up", len(data), time.monotonic())  # counts the drop

    async def _pump(self, c: Connection, src: asyncio.StreamReader, dst: asyncio.StreamWriter, direction: str) -> None:
        queue: asyncio.Queue = asyncio.Queue(QUEUE_CHUNKS)
        writer = asyncio.create_task(self._write(c, queue, dst, direction))
        c.tasks.append(writer)
        imp, bucket, stream = self.control.impairment, self.buckets[direction], f"{c.cid}:{direction}"
        try:
            while True:
                size = CHUNK_THROTTLED if self.control.settings.rate_kbit else CHUNK_FAST
                data = await src.read(size)
                if not data:
                    break
                wait = bucket.reserve(len(data), time.monotonic())
                if wait > 0:
                    await asyncio.sleep(wait)
                verdict = imp.chunk(stream, len(data), time.monotonic())
                if verdict.drop:
                    c.tainted = True
                    continue
                await queue.put((verdict.release, data))
        except (ConnectionError, OSError):
            pass
        await queue.put(None)   # end of stream, after what is queued
        await writer

    async def _write(self, c: Connection, queue: asyncio.Queue, dst: asyncio.StreamWriter, direction: str) -> None:
        try:
            while (item := await queue.get()) is not None:
                release, data = item
                wait = release - time.monotonic()
                if wait > 0:
                    await asyncio.sleep(wait)
                if not self.control.settings.up:   # went down while it was on the air
                    c.tainted = True
                    continue
                dst.write(data)
                await dst.drain()
                c.bytes[direction] += len(data)
        except (ConnectionError, OSError):
            pass
        if not self.control.settings.up:
            await c.closed.wait()              # a FIN does not cross a dead radio either
        c.close()

    async def serve(self, stop: asyncio.Event | None = None, ready=None) -> None:
        self.loop = asyncio.get_running_loop()
        server = await asyncio.start_server(self._handle, *self.listen, reuse_address=True)
        log.info("relay %s:%d -> %s:%d (%s)", *self.listen, *self.upstream,
                 describe(self.control.settings))
        if ready is not None:
            ready()
        async with server:
            if stop is None:
                await server.serve_forever()
            else:
                await stop.wait()
        self.reset()


def main(cfg, schedule_file: str | None = None) -> int:
    """``airint link relay``: the relay and its control API until SIGINT/SIGTERM."""
    from services.link.control import serve_control, split_hostport
    from services.runtime import stop_event

    link = cfg.link
    setup_logging("link", cfg.runtime.log_level)
    control = LinkControl(settings_from_config(cfg), seed=link.seed)
    relay = Relay(control, split_hostport(link.relay_listen), split_hostport(link.base_link_listen))
    server = serve_control(control, *split_hostport(link.control))
    if schedule_file:
        control.start_schedule(load_schedule(schedule_file))
    stop = stop_event()

    async def run():
        done = asyncio.Event()
        loop = asyncio.get_running_loop()
        import threading
        threading.Thread(target=lambda: (stop.wait(), loop.call_soon_threadsafe(done.set)), daemon=True).start()
        await relay.serve(done)

    try:
        asyncio.run(run())
    finally:
        control.stop_schedule()
        server.shutdown()
    return 0
