"""Kinematics of the robot model: inverse and forward kinematics, the FK velocity baseline and its σ band
(:mod:`.fk`, paper §5.2).
A rigid platform's forward kinematics is :mod:`.rigid`.

Uses the robot model (:mod:`cdpr_cli.core.mechanics`) only.
"""
