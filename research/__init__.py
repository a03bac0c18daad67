"""Research probes of the detector, not part of the product; each backs numbers in docs/detector.md.

Each is a module with a ``main(argv=None) -> int`` (``.venv/bin/python -m research.<probe> --help``),
smoke-tested on a few photos in ``tests/test_research.py``:

* ``probe_proposals``: the share of novel-class objects the RPN proposes, and what more proposals cost;
* ``probe_representation``: which frozen RoI representation tells the novel classes apart from 1-3 boxes;
* ``probe_same_object``: after one box on a new object, how often the robot boxes it again later.
"""
