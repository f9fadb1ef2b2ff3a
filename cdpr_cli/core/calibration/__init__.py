"""The geometry a robot really has, identified from data (:mod:`.identify`: exit points, l0, winch radii and
angle offsets), and the poses that make good data for it (:mod:`.plan`, a D-optimal design).

Uses the robot model, and the wrench-feasible workspace and tension distribution of
:mod:`cdpr_cli.core.simulation.control`.
"""
