"""The numerical core: pure numpy/scipy on arrays and small frozen dataclasses.

Nothing in this package imports click, matplotlib, the file adapters (``cdpr_cli.ingest``), the
report layer or the CLI; ``tests/test_architecture.py`` enforces it, and that its parts point down:

* :mod:`~cdpr_cli.core.mechanics` — the robot model (the ground floor);
* :mod:`~cdpr_cli.core.kinematics`, :mod:`~cdpr_cli.core.estimators`, :mod:`~cdpr_cli.core.simulation` — each on
  the robot model alone, none on another;
* :mod:`~cdpr_cli.core.evaluation` (on the estimators' results), :mod:`~cdpr_cli.core.checks` (on the
  kinematics) and :mod:`~cdpr_cli.core.calibration` (on the simulator's wrench-feasible workspace).
"""
