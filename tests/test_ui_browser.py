"""The operator's page in a real browser: Debian's headless Chromium driven by Playwright.

Router (fixture), `airint base inbox` and `airint ui` as real processes; this test is the robot
(publishes scenes, status and liveliness, listens for feedback) and the trainer (listens for
annotations). It opens the page, sees scenes arrive live, presses N, draws a box with the mouse,
types a label, presses Enter, and checks what arrived where. Screenshot: test-artifacts/ui.png.
"""
from __future__ import annotations

import contextlib
import os
import time

import httpx
import pytest

from shared.wire.bus import Mailbox, open_session, put, subscribe, wait_until
from shared.wire.protocol import Annotation, Feedback, Keys, Status, decode
from tests.basestation import base_cfg, make_scene
from tests.procs import REPO, Service, free_port

pytestmark = [pytest.mark.browser, pytest.mark.zenoh]
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync"]
KEYS = Keys("airint")
ROBOT = "robot1"
ARTIFACTS = REPO / "test-artifacts"


@pytest.fixture
def chromium():
    if not os.path.exists(CHROMIUM):
        pytest.skip(f"{CHROMIUM} is missing: `apt-get install chromium` (scripts/setup.sh does it as root)")
    sync_api = pytest.importorskip("playwright.sync_api", reason="the playwright Python package is not installed")
    with sync_api.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS, timeout=30_000)
        try:
            yield browser
        finally:
            browser.close()


@contextlib.contextmanager
def inbox_and_ui(zenoh_router, tmp_path, ui_args=()):
    """`airint base inbox` and `airint ui` on the router, on a store under tmp_path: the UI's URL."""
    port = free_port()
    common = ["--connect", zenoh_router, "--data-dir", str(tmp_path / "base")]
    procs = [Service("inbox", ["base", "inbox", *common]),
             Service("ui", ["ui", *common, "--port", str(port), *ui_args])]
    url = f"http://127.0.0.1:{port}"
    try:
        def ui_up():
            try:
                return httpx.get(f"{url}/api/status", timeout=1).json()["inbox"]["up"]
            except (httpx.HTTPError, ValueError, KeyError):
                return False

        if not wait_until(ui_up, 40, period=0.2):
            pytest.fail("inbox/ui did not start:\n" + "\n".join(f"--- {p.name}\n{p.output}" for p in procs))
        yield url
    finally:
        for p in procs:
            p.stop(timeout=10)
        for p in procs:
            assert "Traceback" not in p.output, f"{p.name} crashed:\n{p.output}"


@pytest.fixture
def base_processes(zenoh_router, tmp_path):
    with inbox_and_ui(zenoh_router, tmp_path) as url:
        yield url, zenoh_router


def test_operator_judges_and_annotates_in_the_browser(chromium, base_processes, tmp_path):
    url, endpoint = base_processes
    cfg = base_cfg(tmp_path, endpoint)
    robot = open_session(cfg.zenoh)
    feedback, annotations = Mailbox(), Mailbox()
    subs = [subscribe(robot, KEYS.feedback(ROBOT), feedback), subscribe(robot, KEYS.annotation(), annotations)]
    tokens = [robot.liveliness().declare_token(KEYS.alive(ROBOT, s)) for s in ("camera", "filter")]

    def send_status():
        status = Status(ROBOT, "filter", time.time(), 5.0, {"outbox_count": 0})
        put(robot, KEYS.status(ROBOT), status.encode(), "status")
    try:
        page = chromium.new_page(viewport={"width": 1280, "height": 800})
        page.set_default_timeout(10_000)
        console_errors = []
        page.on("pageerror", lambda e: console_errors.append(str(e)))
        page.goto(url)
        page.wait_for_selector("#live.live")                      # the WebSocket is connected
        assert page.locator("#empty").is_visible()

        # 1. A scene arrives live; N sends "uninteresting" to the robot.
        put(robot, KEYS.scene(ROBOT, 1), make_scene(ROBOT, 1, score=0.8).encode(), "scene")
        page.wait_for_selector('#frame[data-seq="1"]', state="visible")
        page.keyboard.press("n")
        assert feedback.wait(10), "no feedback reached the robot"
        [(key, payload)] = feedback.drain()
        fb = decode(Feedback, payload)
        assert (key, fb.robot, fb.seq, fb.verdict) == (KEYS.feedback(ROBOT), ROBOT, 1, "uninteresting")
        page.wait_for_selector("#empty", state="visible")

        # 2. A detector-flagged scene of another size, and a lesser one behind it.
        W, H = 400, 300
        detector_box = [{"box": [250.0, 40.0, 380.0, 150.0], "label": "fish", "score": 0.72}]
        put(robot, KEYS.scene(ROBOT, 2), make_scene(ROBOT, 2, score=0.9, width=W, height=H, boxes=detector_box,
                                                    seed=11).encode(), "scene")
        put(robot, KEYS.scene(ROBOT, 3), make_scene(ROBOT, 3, score=0.4, seed=12).encode(), "scene")
        send_status()
        page.wait_for_selector('#frame[data-seq="2"]', state="visible")
        page.wait_for_function("() => document.getElementById('meta-waiting').textContent === '2 waiting'")
        page.wait_for_function("() => { const i = document.getElementById('scene-img'); "
                               "return i.complete && i.naturalWidth > 0 }")
        assert page.locator("#overlay .box.detector").count() == 1

        # 3. I, drag a box, take it back with Backspace, drag the real one, type a label.
        page.keyboard.press("i")
        page.wait_for_selector('body[data-mode="draw"]')
        img = page.locator("#scene-img").bounding_box()
        assert img["width"] > W                                   # shown larger than its own pixels

        def drag(fx0, fy0, fx1, fy1):
            x0, y0 = img["x"] + fx0 * img["width"], img["y"] + fy0 * img["height"]
            x1, y1 = img["x"] + fx1 * img["width"], img["y"] + fy1 * img["height"]
            page.mouse.move(x0, y0)
            page.mouse.down()
            page.mouse.move(x1, y1, steps=8)
            page.mouse.up()
            return x0, y0, x1, y1

        drag(0.05, 0.05, 0.2, 0.2)
        assert page.locator("#overlay .box.mine").count() == 1
        page.keyboard.press("Backspace")                          # the label field is empty: removes the box
        assert page.locator("#overlay .box.mine").count() == 0
        x0, y0, x1, y1 = drag(0.15, 0.3, 0.55, 0.8)
        page.keyboard.type("starfish")
        send_status()
        page.wait_for_function("() => document.querySelector('#robots .link')?.textContent === 'up'"
                               " && document.getElementById('robots-bar').textContent.includes('2 pending')"
                               " && document.getElementById('robots').textContent.includes('0 unacked')")
        ARTIFACTS.mkdir(exist_ok=True)
        page.screenshot(path=str(ARTIFACTS / "ui.png"))
        page.keyboard.press("Enter")

        # 4. The annotation is stored in the image's own pixels and reaches the trainer's key.
        expected = [(x0 - img["x"]) * W / img["width"], (y0 - img["y"]) * H / img["height"],
                    (x1 - img["x"]) * W / img["width"], (y1 - img["y"]) * H / img["height"]]
        assert annotations.wait(10), "no annotation on airint/base/annotation"
        [(key, payload)] = annotations.drain()
        msg = decode(Annotation, payload)
        assert (key, msg.robot, msg.seq, msg.width, msg.height) == ("airint/base/annotation", ROBOT, 2, W, H)
        [b] = msg.boxes
        assert b["label"] == "starfish"
        assert all(abs(got - want) <= 2 for got, want in zip(b["box"], expected)), (b["box"], expected)
        [stored] = httpx.get(f"{url}/api/annotations").json()
        assert stored["id"] == msg.id and stored["boxes"] == [{"box": b["box"], "label": "starfish"}]
        assert [c["name"] for c in httpx.get(f"{url}/api/classes").json()] == ["starfish"]

        # 5. The page moved on to the next scene; a better arrival does not replace it, S skips to it.
        page.wait_for_selector('#frame[data-seq="3"]', state="visible")
        assert page.locator('body[data-mode="view"]').count() == 1
        put(robot, KEYS.scene(ROBOT, 4), make_scene(ROBOT, 4, score=0.95).encode(), "scene")
        page.wait_for_function("() => document.getElementById('meta-waiting').textContent === '2 waiting'")
        assert page.locator("#frame").get_attribute("data-seq") == "3"   # a better arrival does not steal the screen
        page.keyboard.press("s")
        page.wait_for_selector('#frame[data-seq="4"]', state="visible")

        # 6. Esc leaves drawing mode; two boxes: the label typed before the second drag is the first's.
        page.keyboard.press("i")
        page.keyboard.press("Escape")
        page.wait_for_selector('body[data-mode="view"]')
        page.keyboard.press("i")
        img = page.locator("#scene-img").bounding_box()
        drag(0.1, 0.1, 0.3, 0.3)
        page.keyboard.type("crab")
        drag(0.5, 0.5, 0.9, 0.9)
        page.keyboard.type("eel")
        page.keyboard.press("Enter")
        assert annotations.wait(10)
        [(_, payload)] = annotations.drain()
        two = decode(Annotation, payload)
        assert (two.seq, [b["label"] for b in two.boxes]) == (4, ["crab", "eel"])
        assert two.boxes[0]["box"][2] < two.boxes[1]["box"][0]
        uninteresting = httpx.get(f"{url}/api/scenes?status=uninteresting").json()["scenes"]
        assert [s["seq"] for s in uninteresting] == [1]
        assert console_errors == []
        page.close()
    finally:
        for t in tokens:
            t.undeclare()
        for s in subs:
            s.undeclare()
        robot.close()


@pytest.fixture
def base_with_link(zenoh_router, tmp_path):
    """A real link control API (what `airint link relay` serves) and `airint base inbox` + `airint ui`
    with ``--link-control`` pointing at it."""
    from services.link.control import LinkControl, serve_control

    control = LinkControl(seed=1)
    control_port = free_port()
    server = serve_control(control, "127.0.0.1", control_port)
    try:
        with inbox_and_ui(zenoh_router, tmp_path, ["--link-control", f"127.0.0.1:{control_port}"]) as url:
            yield url, zenoh_router, control, server
    finally:
        server.shutdown()
        server.server_close()


def test_link_panel_shows_and_changes_the_link(chromium, base_with_link, tmp_path):
    url, endpoint, control, server = base_with_link
    robot = open_session(base_cfg(tmp_path, endpoint).zenoh)
    token = robot.liveliness().declare_token(KEYS.alive(ROBOT, "filter"))
    put(robot, KEYS.status(ROBOT), Status(ROBOT, "filter", time.time(), 5.0, {"outbox_count": 0}).encode(), "status")
    card = '#links .link-card[data-link="link"]'

    def link_state_is(text):
        page.wait_for_function(f"() => document.querySelector('{card} .link-state')?.textContent === '{text}'"
                               f" && document.querySelector('#robots .robot-link')?.textContent === '{text}'")

    try:
        page = chromium.new_page(viewport={"width": 1280, "height": 800})
        page.set_default_timeout(10_000)
        console_errors = []
        page.on("pageerror", lambda e: console_errors.append(str(e)))
        page.goto(url)
        page.wait_for_selector("#live.live")
        link_state_is("up")                                        # the panel and the robot's indicator
        assert "every robot" in page.locator(f"{card} .link-summary").text_content()

        page.click(f"{card} .link-down")
        link_state_is("down")
        assert control.settings.up is False                        # the real link went down

        page.fill(f"{card} .link-loss", "30")
        page.fill(f"{card} .link-delay", "100")
        page.click(f"{card} .link-apply")
        page.click(f"{card} .link-up")
        link_state_is("impaired")
        s = control.settings
        assert (s.up, s.loss_pct, s.delay_ms) == (True, 30.0, 100.0)
        ARTIFACTS.mkdir(exist_ok=True)
        page.screenshot(path=str(ARTIFACTS / "ui-link.png"))

        server.shutdown()                                          # the emulator goes away: the page says so
        server.server_close()
        link_state_is("unreachable")
        page.click(f"{card} .link-down")
        page.wait_for_selector("#toast.err")
        assert "not reachable" in page.locator("#toast").text_content()
        assert console_errors == []
        page.close()
    finally:
        token.undeclare()
        robot.close()
