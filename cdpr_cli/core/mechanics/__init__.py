"""The robot model: the robot's description (:mod:`.robot`), its swivelling exit pulleys (:mod:`.pulleys`), the
constraint equations and dynamics terms of its redundant-coordinate model (:mod:`.model`, paper §2) and the
four ways to turn its index-3 DAEs into accelerations and multipliers (:mod:`.formulations`).
A rigid platform's model (planar or spatial) is :mod:`.rigid`.

The ground floor of the core: it imports no other part of it, and every other part may import it.
"""
