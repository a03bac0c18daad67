"""The ``airint`` command line: parsers only; every command imports what it runs when it runs.

Nothing in the product imports this package (``tests/test_layout.py`` checks).
"""
