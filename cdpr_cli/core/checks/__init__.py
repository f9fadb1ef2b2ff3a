"""A log checked before it is estimated: its time axis (:mod:`.timeline`) and its angles and efforts against
the robot's geometry and statics (:mod:`.wiring`).

Uses the kinematics and the robot model; no other part of the core uses it.
"""
