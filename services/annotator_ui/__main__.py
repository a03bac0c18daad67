"""``python -m services.annotator_ui [flags]`` = ``airint ui [flags]``."""
import sys

from services.cli import main

sys.exit(main(["ui", *sys.argv[1:]]))
