"""``airint link …``: the link emulator, the base router of the topology, and the control client."""
from __future__ import annotations

import argparse
import importlib


def _control_flag(p: argparse.ArgumentParser) -> None:
    p.add_argument("--control", dest="link.control", metavar="HOST:PORT",
                   help="the link's control API (config link.control, default 127.0.0.1:7480)")


def _impairment_flags(p: argparse.ArgumentParser, config: bool) -> None:
    def dest(name):
        return f"link.{name}" if config else name

    p.add_argument("--loss", dest=dest("loss_pct"), type=float, metavar="PCT", help="loss in percent")
    p.add_argument("--delay-ms", dest=dest("delay_ms"), type=float, help="one-way delay in ms")
    p.add_argument("--jitter-ms", dest=dest("jitter_ms"), type=float, help="± uniform jitter in ms")
    p.add_argument("--rate-kbit", dest=dest("rate_kbit"), type=float, help="rate per direction in kbit/s (0 = unlimited)")
    if not config:
        p.add_argument("--rto-ms", dest="rto_ms", type=float, help="relay: stall per lost chunk (0 = 200 ms + 2 x delay)")


def _relay_args(p):
    p.add_argument("--listen", dest="link.relay_listen", metavar="HOST:PORT", help="robot end (config link.relay_listen)")
    p.add_argument("--upstream", dest="link.base_link_listen", metavar="HOST:PORT",
                   help="base end: the base router's link endpoint (config link.base_link_listen)")
    _control_flag(p)
    _impairment_flags(p, config=True)
    p.add_argument("--seed", dest="link.seed", type=int, help="seed of the random decisions (config link.seed)")
    p.add_argument("--schedule", metavar="FILE", help="run this schedule (TOML or JSON) from the start")


def _tun_args(p):
    p.add_argument("--robot-ns", required=True, help="robot-side network namespace")
    p.add_argument("--base-ns", required=True, help="base-side network namespace")
    p.add_argument("--setup", action="store_true", help="create both namespaces first (and delete them at exit)")
    _control_flag(p)
    _impairment_flags(p, config=True)
    p.add_argument("--seed", dest="link.seed", type=int, help="seed of the random decisions (config link.seed)")


def _router_args(p):
    p.add_argument("--listen", nargs="+", metavar="ENDPOINT",
                   help="endpoints for the base services (config link.base_router_listen)")
    p.add_argument("--link", metavar="HOST:PORT", help="where the link arrives (config link.base_link_listen)")


def _set_args(p):
    state = p.add_mutually_exclusive_group()
    state.add_argument("--down", action="store_true", help="blackhole: everything silently vanishes, both ways")
    state.add_argument("--up", action="store_true", help="the link carries again")
    _impairment_flags(p, config=False)
    p.add_argument("--clear", action="store_true", help="back to a perfect link (up, no loss, delay or rate limit)")
    p.add_argument("--reset", action="store_true", help="cut every connection (after the other changes)")
    _control_flag(p)


def _schedule_args(p):
    p.add_argument("file", nargs="?", help="schedule file (.toml or .json)")
    p.add_argument("--stop", action="store_true", help="stop the running schedule")
    _control_flag(p)


def _control_command(name: str):
    return lambda a, cfg: importlib.import_module("services.link.control").run_command(name, a, cfg)


def commands(Command) -> tuple:
    """The ``airint link`` entries of :data:`cli.main.COMMANDS` (``Command`` is its record type)."""
    mod = importlib.import_module
    return (
        Command(("link", "relay"), "TCP relay between the robot and the base router that impairs (no root needed)",
                "Accept the robot peers' connections on --listen, forward each to --upstream (the base router's "
                "link endpoint) through the impairments; control API on --control.", _relay_args,
                lambda a, cfg: mod("services.link.relay").main(cfg, a.schedule)),
        Command(("link", "tun"), "TUN forwarder between two network namespaces that impairs packets (root)",
                "Forward IP packets between the TUN devices of two network namespaces (made by `--setup` or by the "
                "chaos tests), dropping and delaying them.", _tun_args,
                lambda a, cfg: mod("services.link.tun").main(cfg, a.robot_ns, a.base_ns, setup=a.setup)),
        Command(("link", "router"), "the base router: base services and, through the link, the robot's peers",
                "Listens for the base services (link.base_router_listen) and for the link (link.base_link_listen), "
                "where every robot service arrives as a zenoh peer with one TCP connection per priority band.",
                _router_args, lambda a, cfg: mod("services.link.router").main(cfg, a.listen, a.link)),
        Command(("link", "set"), "change the link now: --down, --up, --loss, --delay-ms, --rate-kbit, --reset",
                "Change only the settings given, e.g. `airint link set --loss 30 --delay-ms 100 --rate-kbit 1000`, "
                "`airint link set --down`, `airint link set --reset`.", _set_args, _control_command("set")),
        Command(("link", "status"), "the link's settings, counters and connections (JSON)",
                "Print the link emulator's status as JSON.", _control_flag, _control_command("status")),
        Command(("link", "schedule"), "run a scripted schedule (flapping, outage at t=...) on the link",
                "Post a schedule file (TOML or JSON, see docs/link.md) to the running emulator; it replaces a "
                "running schedule. --stop ends the running one.", _schedule_args, _control_command("schedule")),
    )
