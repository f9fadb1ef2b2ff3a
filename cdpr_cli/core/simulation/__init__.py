"""The ground-truth simulator: desired motions (:mod:`.trajectories`), the controller (:mod:`.control`),
the sensor models (:mod:`.sensors`) and the sampled-data loop of the true robot (:mod:`.simulate`).
A rigid platform's simulator is :mod:`.rigid`.

Uses the robot model (:mod:`cdpr_cli.core.mechanics`) only.
"""
