"""The link emulator between the robot peers and the base router (docs/link.md).

``relay``: a TCP relay (no root; ``make run``, docker compose). ``tun``: a TUN forwarder between
two network namespaces (root; the chaos tests). Both are driven by ``control``: one small HTTP
JSON API on 127.0.0.1 that ``airint link set/status/schedule`` talks to. The decisions (what to
drop, delay, throttle) are ``services.link.emulator``'s.
"""
