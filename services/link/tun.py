"""``airint link tun``: a user-space packet forwarder between two network namespaces (root only).

::

  robot netns                                   base netns
  10.77.0.1 ── tun device ══ this forwarder ══ tun device ── 10.77.0.2
                             (services.link.emulator.Impairment per packet: drop, delay, jitter, rate)

The two namespaces have no other path between them, so every IP packet between the robot side and
the base side crosses the forwarder, which decides per packet (``Impairment.packet``): dropped when
the link is down or by the loss rate (the kernel's TCP then retransmits, for real), else held for
delay ± jitter, paced by a token bucket and a bounded queue (tail drop beyond 150 ms of traffic at
the set rate, at least 16 kB, as a radio modem's buffer does). ``reset`` kills the link's TCP sockets in both namespaces (``ss -K -t``, checked after).
This kernel has no netem, so this is how the chaos tests get real packet loss.

:class:`NetnsPair` creates and always removes the namespaces; :class:`TunForwarder` opens one TUN
device in each (``setns`` on this thread, then back) and forwards until stopped.
"""
from __future__ import annotations

import ctypes
import fcntl
import heapq
import logging
import os
import select
import struct
import subprocess
import threading
import time
import uuid

from services.link.emulator import LinkSettings, TokenBucket, settings_from_config
from services.link.control import LinkControl, describe, serve_control, split_hostport

log = logging.getLogger("link")

TUNSETIFF = 0x400454CA
IFF_TUN, IFF_NO_PI = 0x0001, 0x1000
CLONE_NEWNET = 0x40000000
ROBOT_IP, BASE_IP = "10.77.0.1", "10.77.0.2"
_libc = ctypes.CDLL(None, use_errno=True)


def run_ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, check=check, timeout=10)


def _setns(path: str) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        if _libc.setns(fd, CLONE_NEWNET) != 0:
            raise OSError(ctypes.get_errno(), f"setns {path}")
    finally:
        os.close(fd)


def open_tun_in(netns: str, name: str) -> int:
    """A TUN device ``name`` created inside network namespace ``netns``; returns its fd."""
    here = os.open("/proc/thread-self/ns/net", os.O_RDONLY)
    try:
        _setns(f"/run/netns/{netns}")
        fd = os.open("/dev/net/tun", os.O_RDWR)
        fcntl.ioctl(fd, TUNSETIFF, struct.pack("16sH", name.encode(), IFF_TUN | IFF_NO_PI))
    finally:
        if _libc.setns(here, CLONE_NEWNET) != 0:
            raise OSError(ctypes.get_errno(), "setns back")
        os.close(here)
    return fd


class NetnsPair:
    """Two fresh network namespaces (unique names), loopback up; ``close`` always deletes them."""

    def __init__(self, tag: str | None = None):
        tag = tag or uuid.uuid4().hex[:8]
        self.robot, self.base = f"airint-r-{tag}", f"airint-b-{tag}"
        self.robot_ip, self.base_ip = ROBOT_IP, BASE_IP
        self.created: list[str] = []
        try:
            for ns in (self.robot, self.base):
                run_ip("netns", "add", ns)
                self.created.append(ns)
                run_ip("-n", ns, "link", "set", "lo", "up")
        except Exception:
            self.close()
            raise

    def exec_prefix(self, side: str) -> list[str]:
        return ["ip", "netns", "exec", self.robot if side == "robot" else self.base]

    def close(self) -> None:
        for ns in reversed(self.created):
            run_ip("netns", "del", ns, check=False)
        self.created.clear()


class TunForwarder:
    """Forwards packets between the two namespaces' TUN devices through ``control``'s impairment."""

    def __init__(self, control: LinkControl, robot_ns: str, base_ns: str, queue_s: float = 0.15,
                 min_queue_bytes: int = 16_000, unlimited_queue_bytes: int = 1_000_000):
        self.control = control
        self.robot_ns, self.base_ns = robot_ns, base_ns
        # The radio's buffer per direction: at most queue_s of traffic at the set rate (tail drop
        # beyond), so a bulk TCP flow cannot park seconds of data in front of everyone else.
        self.queue_s, self.min_queue_bytes, self.unlimited_queue_bytes = queue_s, min_queue_bytes, unlimited_queue_bytes
        self.fds = {"up": open_tun_in(robot_ns, "tun-link"), "down": open_tun_in(base_ns, "tun-link")}
        for ns, me, peer in ((robot_ns, ROBOT_IP, BASE_IP), (base_ns, BASE_IP, ROBOT_IP)):
            run_ip("-n", ns, "addr", "add", me, "peer", peer, "dev", "tun-link")
            run_ip("-n", ns, "link", "set", "tun-link", "up")
        s = control.settings
        self.buckets = {"up": TokenBucket(s.rate_kbit, 3000), "down": TokenBucket(s.rate_kbit, 3000)}
        self.queued = {"up": 0, "down": 0}
        self.tail_dropped = 0
        self._heap: list = []
        self._cond = threading.Condition()
        self._seq = 0
        self._stop = threading.Event()
        self.last_reset: dict | None = None     # {"killed": {"robot": n, "base": n}, "left": {...}}
        control.on_change.append(self._changed)
        control.on_reset.append(self.reset)
        control.status_extra = self.status
        self.threads = [threading.Thread(target=self._read, daemon=True, name="tun-read"),
                        threading.Thread(target=self._write, daemon=True, name="tun-write")]
        for t in self.threads:
            t.start()

    def _changed(self, old: LinkSettings, new: LinkSettings) -> None:
        for b in self.buckets.values():
            b.set_rate(new.rate_kbit)

    def queue_limit(self) -> int:
        rate = self.control.settings.rate_kbit * 1000 / 8
        return max(self.min_queue_bytes, int(rate * self.queue_s)) if rate else self.unlimited_queue_bytes

    def status(self) -> dict:
        return {"kind": "tun", "queue_limit_bytes": self.queue_limit(), "robot_ns": self.robot_ns, "base_ns": self.base_ns, "queued_bytes": dict(self.queued),
                "tail_dropped": self.tail_dropped, "last_reset": self.last_reset}

    def reset(self) -> None:
        """Kill the TCP sockets that use the link in both namespaces (they see a reset).

        ``ss -K -t dst PEER`` in each namespace, so each side is cut locally even while the link is
        down (no RST could cross it). TCP only: without ``-t`` ss also dumps DCCP, which kernels
        since 6.16 lack ("RTNETLINK answers: Invalid argument"). v4-mapped sockets of dual-stack
        listeners match too. ``ss -K`` silently skips a socket it cannot destroy (kernel without
        CONFIG_INET_DIAG_DESTROY), so each namespace is listed again after the kill, killed once
        more if something survived, and what still survives is logged as an error.
        """
        killed, left = {}, {}
        for side, ns, peer in (("robot", self.robot_ns, BASE_IP), ("base", self.base_ns, ROBOT_IP)):
            got = self._ss(ns, peer, kill=True)
            remaining = self._ss(ns, peer, kill=False)
            if remaining:                       # raced in during the dump, or could not be destroyed
                got += self._ss(ns, peer, kill=True)
                remaining = self._ss(ns, peer, kill=False)
            killed[side], left[side] = len(got), len(remaining)
            if remaining:
                log.error("reset in %s: %d TCP socket(s) to %s survived ss -K (kernel without "
                          "CONFIG_INET_DIAG_DESTROY?): %s", ns, len(remaining), peer, "; ".join(remaining))
        self.last_reset = {"killed": killed, "left": left}
        log.info("reset: killed %d TCP socket(s) in the robot namespace, %d in the base namespace%s",
                 killed["robot"], killed["base"], "" if not any(left.values()) else f", {left} left")

    def _ss(self, ns: str, peer: str, kill: bool) -> list[str]:
        """The TCP sockets in ``ns`` connected to ``peer`` (``ss`` lines); ``kill``: destroyed ones."""
        cmd = ["ip", "netns", "exec", ns, "ss", "-H", "-t", "-n", *(["-K"] if kill else []), "dst", peer]
        try:
            r = subprocess.run(cmd, capture_output=True, text=True, timeout=10)
        except (OSError, subprocess.SubprocessError) as e:
            log.error("reset in %s: %s failed: %s", ns, " ".join(cmd[4:]), e)
            return []
        if r.returncode != 0 or r.stderr.strip():
            log.warning("reset in %s: %s: exit %d: %s", ns, " ".join(cmd[4:]), r.returncode, r.stderr.strip())
        return [" ".join(line.split()) for line in r.stdout.splitlines() if line.strip()]

    def _read(self) -> None:
        fd_dir = {fd: d for d, fd in self.fds.items()}
        imp = self.control.impairment
        while not self._stop.is_set():
            ready, _, _ = select.select(list(fd_dir), [], [], 0.2)
            for fd in ready:
                try:
                    packet = os.read(fd, 65535)
                except OSError:
                    continue
                d = fd_dir[fd]
                now = time.monotonic()
                with self.control.lock:
                    verdict = imp.packet(d, len(packet), now)
                if verdict.drop:
                    continue
                if self.queued[d] + len(packet) > self.queue_limit():
                    self.tail_dropped += 1          # the radio's buffer is full
                    continue
                release = max(verdict.release, now + self.buckets[d].reserve(len(packet), now))
                with self._cond:
                    self.queued[d] += len(packet)
                    self._seq += 1
                    heapq.heappush(self._heap, (release, self._seq, d, packet))
                    self._cond.notify()

    def _write(self) -> None:
        out = {"up": self.fds["down"], "down": self.fds["up"]}   # up: robot → base, written into the base's tun
        while not self._stop.is_set():
            with self._cond:
                if not self._heap:
                    self._cond.wait(0.2)
                    continue
                release, _, d, packet = self._heap[0]
                wait = release - time.monotonic()
                if wait > 0:
                    self._cond.wait(min(wait, 0.2))
                    continue
                heapq.heappop(self._heap)
                self.queued[d] -= len(packet)
            if not self.control.settings.up:        # went down while the packet was on the air
                continue
            try:
                os.write(out[d], packet)
            except OSError:
                pass

    def close(self) -> None:
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        for t in self.threads:
            t.join(2)
        for fd in self.fds.values():
            os.close(fd)


def main(cfg, robot_ns: str, base_ns: str, setup: bool = False) -> int:
    from shared.logs import setup_logging
    from services.runtime import stop_event

    setup_logging("link", cfg.runtime.log_level)
    if os.geteuid() != 0:
        log.error("airint link tun needs root (network namespaces and TUN devices)")
        return 2
    stop = stop_event()
    pair = None
    if setup:
        tag = robot_ns.removeprefix("airint-r-")
        pair = NetnsPair(tag)
        robot_ns, base_ns = pair.robot, pair.base
    control = LinkControl(settings_from_config(cfg), seed=cfg.link.seed)
    fwd = TunForwarder(control, robot_ns, base_ns)
    server = serve_control(control, *split_hostport(cfg.link.control))
    log.info("tun forwarder %s (%s) <-> %s (%s): %s", robot_ns, ROBOT_IP, base_ns, BASE_IP, describe(control.settings))
    try:
        while not stop.wait(0.5):
            pass
    finally:
        control.stop_schedule()
        server.shutdown()
        fwd.close()
        if pair is not None:
            pair.close()
    return 0
