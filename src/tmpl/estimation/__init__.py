"""Pose estimation over time from several cameras (Di Stefano et al., Sec. II.C, eq. 2-34).

- :mod:`.kalman`      linear Kalman filter for position, Joseph-form update (eq. 12-15)
- :mod:`.quat_ukf`    unscented Kalman filter on unit quaternions (eq. 16-31)
- :mod:`.estimators`  estimator I (base frame, fixed cameras stacked) and II (hand frame, u_k input)
- :mod:`.fusion`      estimate II into the base frame, inverse-covariance fusion on the manifold (eq. 32-34)
- :mod:`.run`         both estimators and the fusion over a measurement sequence
- :mod:`.report`      the paper's Table II and Figures 6-7

Nothing here imports detection, rendering or numba.
"""
