"""``airint robot camera``: publish frames from a source at a steady rate on ``{p}/{robot}/frame``."""
from __future__ import annotations

import time

import cv2
import numpy as np

from shared.wire.bus import RateMeter, declare_publisher
from shared.wire.protocol import Frame, Keys, ProtocolError, decode
from services.robot.sources import SourceError, frames
from services.link.topology import service_sessions
from services.runtime import StatusReporter, start_service, stop_event


def encode_jpeg(img, quality: int) -> bytes:
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError("JPEG encoding failed")
    return buf.tobytes()


def decode_frame(payload: bytes) -> tuple[Frame, np.ndarray]:
    """A ``frame`` message and its image (BGR), or :class:`ProtocolError` for either being bad."""
    frame = decode(Frame, payload)
    img = cv2.imdecode(np.frombuffer(frame.jpeg, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise ProtocolError("jpeg: cannot be decoded as an image")
    return frame, img


def main(cfg, replay_factory=None) -> int:
    log = start_service("camera", cfg, uses_torch=False)
    stop = stop_event()
    cam, robot, keys = cfg.camera, cfg.bus.robot_id, Keys(cfg.bus.prefix)
    period = 1.0 / cam.fps if cam.fps > 0 else 0.0
    try:
        source = frames(cam.source, cam.loop, replay_factory)
        first = next(source, None)  # open errors surface here, before the session
    except SourceError as e:
        log.error("%s", e)
        return 2
    if first is None:
        log.error("source %s gave no frame", cam.source)
        return 2
    meter = RateMeter()
    seq, img, next_t = 0, first, time.monotonic()
    for opened in service_sessions(cfg, "camera", log, stop):  # a new session only if the guard asks
        session = opened.session
        publisher = declare_publisher(session, keys.frame(robot), "frame")
        token = opened.declare_token()  # after its other declarations; the link guard then checks that the base router holds it
        status = StatusReporter(session, keys, robot, "camera", cfg.runtime.status_period_s)
        log.info("publishing %s at %.1f fps on %s", cam.source, cam.fps, keys.frame(robot))
        while img is not None and not stop.is_set() and not opened.lost:
            if cam.width and cam.height and img.shape[:2] != (cam.height, cam.width):
                img = cv2.resize(img, (cam.width, cam.height), interpolation=cv2.INTER_AREA)
            h, w = img.shape[:2]
            publisher.put(Frame(robot, seq, time.time(), encode_jpeg(img, cam.jpeg_quality), w, h).encode())
            meter.tick()
            status.maybe_publish(meter.rate(), {"frames_published": seq + 1})
            seq += 1
            next_t += period
            stop.wait(max(0.0, next_t - time.monotonic()))
            if time.monotonic() - next_t > 1.0:
                next_t = time.monotonic()  # fell far behind (slow source): do not burst to catch up
            img = next(source, None)
        if not opened.lost:   # a lost session is closed whole; undeclaring could wait on a dead link
            token.undeclare()
            publisher.undeclare()
        if img is None:
            break
    log.info("stopped after %d frames", seq)
    return 0
