"""``python -m cli ARGS`` = ``airint ARGS`` (what the launcher, the evaluation and the tests start)."""
import sys

from cli.main import main

sys.exit(main())
