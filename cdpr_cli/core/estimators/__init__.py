"""The state estimators: the extended Kalman filter's numpy engine (:mod:`.ekf`) beside its compiled one
(:mod:`.ekf_fast`; its numba kernels, small linear algebra and clock are the ``_`` modules), the unscented
time update (:mod:`.ukf`), the consider covariance of the robot's stated geometry uncertainty
(:mod:`.consider`), the packed covariance blocks of a result (:mod:`.packed`), the filter's tuning from
the sensors (:mod:`.tuning`) or by maximum likelihood of its innovations (:mod:`.ml_fit`), and the one
registry of filters, engines and smoothers (:mod:`.registry`).
A rigid platform's filter and smoother (numpy) are :mod:`.rigid_ekf`.

Uses the robot model (:mod:`cdpr_cli.core.mechanics`) only.
"""
