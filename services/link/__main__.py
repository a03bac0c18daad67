"""``python -m services.link COMMAND …``: the ``airint link`` commands without the heavy imports of
the full CLI (the chaos tests start routers and relays this way; ``airint link`` is the same)."""
from __future__ import annotations

import argparse
import sys

from shared.config import ConfigError, load_config
from services.link import cli


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="airint", description="airint link ... without the full CLI's imports")
    parser.add_argument("--config", help="TOML file overlaying the defaults (shared/airint.toml)")
    parser.add_argument("--log-level", dest="runtime.log_level", help="DEBUG, INFO, WARNING, ...")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    cli.register(sub)
    argv = list(sys.argv[1:] if argv is None else argv)
    i = 0
    while i < len(argv) and argv[i] in ("--config", "--log-level"):   # global options come first
        i += 2
    args = parser.parse_args(argv[:i] + ["link"] + argv[i:])
    try:
        cfg = load_config(args.config).override(
            {tuple(k.split(".", 1)): v for k, v in vars(args).items() if "." in k and v is not None})
    except ConfigError as e:
        parser.exit(2, f"airint link: error: {e}\n")
    return cli.dispatch(args, cfg) or 0


if __name__ == "__main__":
    sys.exit(main())
