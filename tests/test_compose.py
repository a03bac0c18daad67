"""docker-compose.yml against the native topology (this machine has no Docker engine).

Every command must be a real ``airint`` subcommand with valid flags; every endpoint a service
dials must be one that another service listens on, on a network they share; robot and base
sides must meet only through a link service; ports and ids must agree with the native defaults.
"""
from __future__ import annotations

import re
from pathlib import Path

import pytest
import yaml

from cli.main import build_parser
from shared.config import load_config

REPO = Path(__file__).resolve().parent.parent
COMPOSE = yaml.safe_load((REPO / "docker-compose.yml").read_text())
SERVICES = COMPOSE["services"]
ROBOT_KINDS = {"camera", "filter", "detector"}
BASE_KINDS = {"router-base", "inbox", "trainer", "ui"}


def flag(cmd: list[str], name: str) -> str | None:
    return cmd[cmd.index(name) + 1] if name in cmd else None


def peers(cmd: list[str]) -> dict[str, str]:
    """A robot peer's ``--peers NAME=ENDPOINT ...`` as {name: endpoint}."""
    if "--peers" not in cmd:
        return {}
    out = {}
    for word in cmd[cmd.index("--peers") + 1:]:
        if word.startswith("--"):
            break
        name, _, endpoint = word.partition("=")
        out[name] = endpoint
    return out


def kind(cmd: list[str]) -> str:
    """What a command runs: camera, filter, ..., router-base, link."""
    words = cmd[1:3]
    if words[:2] == ["link", "router"]:
        return "router-base"
    if words[0] == "link":
        return "link"
    return words[1] if words[0] in ("robot", "base") else words[0]


def parse(cmd: list[str]):
    assert cmd[0] == "airint", cmd
    try:
        return build_parser().parse_args(cmd[1:])
    except SystemExit as e:  # argparse exits on an unknown command or flag
        pytest.fail(f"not a valid airint command line: {' '.join(cmd)} (exit {e.code})")


@pytest.mark.parametrize("name", sorted(SERVICES))
def test_every_command_is_a_real_subcommand(name):
    svc = SERVICES[name]
    parse(svc["command"])
    health = svc.get("healthcheck", {}).get("test", [])
    if len(health) > 1 and health[1] == "airint":
        parse(health[1:])


def test_every_service_has_image_restart_and_healthcheck():
    for name, svc in SERVICES.items():
        assert svc.get("build") == "." and svc.get("image"), name
        assert svc.get("restart") == "unless-stopped", name
        assert svc.get("healthcheck", {}).get("test"), f"{name} has no healthcheck"


def test_the_default_run_has_every_native_process():
    default = {kind(s["command"]) for s in SERVICES.values() if not s.get("profiles")}
    assert default == ROBOT_KINDS | BASE_KINDS | {"link"}


def test_robot_and_base_meet_only_through_a_link():
    nets = {name: set(s["networks"]) for name, s in SERVICES.items()}
    declared = COMPOSE["networks"]
    robot_nets = {n for n in declared if n.startswith("robot")}
    for name, s in SERVICES.items():
        k = kind(s["command"])
        if k in ROBOT_KINDS:
            assert len(nets[name]) == 1 and nets[name] <= robot_nets, name
        elif k in BASE_KINDS:
            assert nets[name] == {"base"}, name
        else:
            assert k == "link" and len(nets[name] & robot_nets) == 1 and "base" in nets[name], name
    for n in robot_nets:
        assert declared[n].get("internal") is True, f"network {n} must be internal: no way out but the link"


def _listeners():
    """(host, port) -> networks, from every --listen/--link a service binds (on all interfaces:
    reached by its service name) and every robot peer's own --peers entry (its service name)."""
    out = {}
    for name, s in SERVICES.items():
        cmd = s["command"]
        binds = []
        if "--listen" in cmd:
            binds.append(flag(cmd, "--listen"))
        if kind(cmd) == "router-base":
            binds.append(flag(cmd, "--link"))
        for b in binds:
            host, port = re.sub(r"^\w+/", "", b).rsplit(":", 1)
            assert host == "0.0.0.0", f"{name} must listen on all interfaces in a container: {b}"
            out[(name, int(port))] = set(s["networks"])
        if kind(cmd) in ROBOT_KINDS:
            own = peers(cmd).get(kind(cmd))
            assert own, f"{name} is a robot service without its own --peers entry"
            host, port = re.sub(r"^\w+/", "", own).rsplit(":", 1)
            assert host == name, f"{name} must listen for its peers at its own name: {own}"
            out[(name, int(port))] = set(s["networks"])
    return out


def test_robot_services_are_peers_of_one_mesh_that_reach_the_base_through_their_link():
    cfg = load_config(env={})
    native = dict(p.split("=", 1) for p in cfg.link.robot_peers)
    meshes = {}
    for name, s in SERVICES.items():
        cmd = s["command"]
        if kind(cmd) not in ROBOT_KINDS:
            continue
        assert flag(cmd, "--mode") == "peer", name
        mesh = peers(cmd)
        assert mesh.keys() == native.keys(), f"{name}: --peers must name every robot service: {mesh}"
        assert all(int(ep.rsplit(":", 1)[1]) == int(native[n].rsplit(":", 1)[1]) for n, ep in mesh.items()), mesh
        (net,) = s["networks"]
        meshes.setdefault(net, set()).add(tuple(sorted(mesh.items())))
        link = flag(cmd, "--link")
        link_svc = [n for n, l in SERVICES.items() if kind(l["command"]) == "link" and net in l["networks"]]
        assert link and link.split(":")[0] in link_svc, f"{name} must reach the base through its own link: {link}"
    assert all(len(m) == 1 for m in meshes.values()), f"the services of one robot disagree on --peers: {meshes}"


def test_every_dialled_endpoint_is_listened_on_a_shared_network():
    listeners = _listeners()
    for name, s in SERVICES.items():
        cmd = s["command"]
        dials = [flag(cmd, "--connect"), flag(cmd, "--upstream")]
        if kind(cmd) in ROBOT_KINDS:
            dials.append(flag(cmd, "--link"))
            dials += [ep for n, ep in peers(cmd).items() if n != kind(cmd)]
        health = s.get("healthcheck", {}).get("test", [])
        if len(health) > 1 and health[1] == "airint":
            dials.append(flag(health[1:], "--connect"))
        for d in filter(None, dials):
            host, port = re.sub(r"^\w+/", "", d).rsplit(":", 1)
            assert (host, int(port)) in listeners, f"{name} dials {d}: nobody listens there"
            assert listeners[host, int(port)] & set(s["networks"]), f"{name} cannot reach {d}: no shared network"


def test_ports_and_keys_agree_with_the_native_defaults():
    cfg = load_config(env={})
    port = lambda endpoint: int(endpoint.rsplit(":", 1)[1])  # noqa: E731
    native = {"link": port(cfg.link.relay_listen), "router-base": port(cfg.link.base_router_listen)}
    for s in SERVICES.values():
        cmd = s["command"]
        k = kind(cmd)
        if k in native:
            assert port(flag(cmd, "--listen")) == native[k], cmd
        if k == "router-base":
            assert port(flag(cmd, "--link")) == port(cfg.link.base_link_listen)
        assert "--prefix" not in cmd or flag(cmd, "--prefix") == cfg.bus.prefix
    ui = SERVICES["ui"]
    assert ui["ports"] == [f"127.0.0.1:{cfg.ui.port}:{flag(ui['command'], '--port')}"]


def test_each_robot_keeps_one_id_on_its_own_network():
    ids = {}
    for name, s in SERVICES.items():
        cmd = s["command"]
        if kind(cmd) in ROBOT_KINDS:
            (net,) = s["networks"]
            ids.setdefault(net, set()).add(flag(cmd, "--robot-id"))
    assert all(len(v) == 1 for v in ids.values()), ids
    assert len({next(iter(v)) for v in ids.values()}) == len(ids), "two robots share an id"


def test_no_volume_is_shared_across_the_link():
    def named(s):
        return {v.split(":")[0] for v in s.get("volumes", []) if not v.startswith((".", "$", "/"))} - {"model-cache"}
    sides = {}
    for name, s in SERVICES.items():
        side = "base" if "base" in s["networks"] and kind(s["command"]) != "link" else s["networks"][0]
        for v in named(s):
            sides.setdefault(v, set()).add(side)
    assert all(len(v) == 1 for v in sides.values()), sides


def test_dockerfile_matches_the_pins():
    text = (REPO / "Dockerfile").read_text()
    assert text.startswith("#") and "FROM python:3.11-slim" in text
    assert "torch==2.14.1" in text and "torchvision==0.29.1" in text
    assert "airint fetch-weights" in text


def test_the_image_holds_every_package_the_airint_command_imports():
    """The image copies each top-level package it installs; one left out (cli/ after the layout
    change) would make every container's `airint` fail at import, and no Docker engine runs here."""
    import tomllib

    copied = {line.split()[1] for line in (REPO / "Dockerfile").read_text().splitlines() if line.startswith("COPY ")}
    include = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"]["find"]["include"]
    needed = {pkg.rstrip("*") for pkg in include} - {"research"}   # the probes are not part of the image
    assert needed <= copied, f"Dockerfile does not COPY {sorted(needed - copied)}"


def test_the_ui_link_panel_reaches_a_link_control_api():
    ui = SERVICES["ui"]
    targets = [ui["command"][i + 1] for i, w in enumerate(ui["command"]) if w == "--link-control"]
    assert targets, "the UI's link panel has no link to drive"
    for t in targets:
        robot, _, address = t.rpartition("=")
        host, port = address.rsplit(":", 1)
        link = SERVICES.get(host)
        assert link is not None and kind(link["command"]) == "link", f"{t}: {host} is not a link service"
        control = flag(link["command"], "--control")
        assert control == f"0.0.0.0:{port}", f"{host}'s control API must listen on 0.0.0.0:{port}, not {control}"
        assert set(link["networks"]) & set(ui["networks"]), f"the UI cannot reach {host}"
        carried = {flag(s["command"], "--robot-id") for s in SERVICES.values()
                   if flag(s["command"], "--robot-id") and set(s["networks"]) & set(link["networks"])}
        assert not robot or robot in carried, f"{t}: {host} carries {sorted(carried)}, not {robot}"
