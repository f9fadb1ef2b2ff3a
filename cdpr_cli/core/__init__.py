"""The numerical core: pure numpy/scipy on arrays and small frozen dataclasses.

Nothing in this package imports click, matplotlib, the file adapters (``cdpr_cli.ingest``), the
report layer or the CLI; ``tests/test_architecture.py`` enforces it.
"""
