"""Estimator I (base frame, fixed cameras stacked) and estimator II (hand frame, u_k input).

Each estimator tracks one pose with a position :class:`~.kalman.KalmanFilter` and an orientation
:class:`~.quat_ukf.QuatUKF`.  Beyond the paper, as a factory cell needs:

- Measurement noise grows with distance (eq. 9) and falls with the detector's confidence
  (:func:`noise_factor`): a camera's sigmas at ``reference_m`` are scaled by
  ``(z / reference_m) ** exponent`` with z the measured depth, and further by the detection's
  quality factor: ``(significance_ref / max(significance, significance_floor)) **
  significance_exponent`` where the detection carries a significance (the detector's ranking: how
  many standard deviations its score lies above chance), else ``(100 / score) ** score_exponent``
  (a detection scoring 50 counts as twice as noisy with the default exponent 1).  An exponent of 0
  switches its factor off; scaling never takes a sigma below ``MIN_SIGMA`` (1 um, 1 urad).  Sigmas
  are per camera axis; the covariance is rotated into the estimator's frame.
- Gating: a detection whose squared Mahalanobis distance (position and orientation innovations
  together, 6 dof) exceeds ``gate_chi2`` (chi-square 6 dof at 0.999 by default) is rejected: a wrong
  template is a gross outlier, not Gaussian noise.
- Initialisation from the first accepted detection with a wide covariance (``init_scale`` times
  its measurement sigmas); if every detection is rejected for ``reinit_after`` consecutive steps
  that had detections, the filter restarts from the newest one (it had locked onto an outlier or lost
  the object).
- Steps with no detection predict only; covariances are kept symmetric positive definite.
- Estimates I and II that stay inconsistent (one locked onto a wrong template, e.g. a part's
  near-symmetric flip) are reconciled: :class:`tmpl.estimation.run.Reconciler`.
- Persistent errors: a fixed camera looks at a part at rest from one place, so its error (a
  template's quantisation, a refinement's false minimum that fits the image as well as the truth)
  repeats at every step instead of averaging out.  Estimator I keeps, besides its stacked filter
  (which gates, predicts and is reported as estimate I), a filter per fixed camera over that
  camera's accepted measurements; each camera's estimate carries ``persistent_share`` of its
  measurement covariance on top of its filter's (:meth:`BaseEstimator.camera_estimates`), and the
  fusion weighs these estimates and estimate II as Student-t sources (``consensus_dof``;
  :func:`tmpl.estimation.fusion.robust_fuse`), so that a camera that disagrees with the others
  counts less the further it lies, where the stacked filter would average it in as confidently
  as a good one.
- Joint measurements (:class:`tmpl.estimation.types.JointMeasurement`): a pose refined against
  several fixed cameras' images at once, with its own covariance in the base frame.  At a step
  that carries one, estimator I takes it in place of the fixed cameras' own measurements (the same
  images: both would count them twice), gated as any; its own filter then stands for the cameras
  it covers in :meth:`BaseEstimator.camera_estimates` while it was updated within the last
  ``joint_stale_after`` steps.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from ..frames import q_from_R_s, qconj_s, qlog_s, qmul_s
from ..workspace import MIN_MEASUREMENT_SIGMA
from .kalman import KalmanFilter, block_diag3, mahalanobis3_s, symmetrize
from .quat_ukf import QuatUKF
from .types import Measurement, PoseEstimate

__all__ = ["EstimatorParams", "PoseEstimate", "BaseEstimator", "HandEstimator", "CHI2_6_999", "noise_factor"]

CHI2_6_999 = 22.4577  # chi-square, 6 degrees of freedom, 0.999 quantile
MIN_SIGMA = MIN_MEASUREMENT_SIGMA  # m and rad: also the smallest sigma after distance and score scaling


@dataclass(frozen=True)
class EstimatorParams:
    """Estimator settings (defaults used by ``tmpl fuse``).

    Attributes
    ----------
    gate_chi2 : float
        Reject a detection above this squared Mahalanobis distance (6 dof); ``inf`` disables gating.
    score_exponent : float
        Measurement sigmas scale by ``(100 / score) ** score_exponent`` (detections without a
        significance).
    significance_ref, significance_floor, significance_exponent : float
        Detections with a significance: sigmas scale by ``(significance_ref / max(significance,
        significance_floor)) ** significance_exponent``; a find ``significance_ref`` standard
        deviations above chance counts with the workspace's sigmas.
    init_scale : float
        The first estimate's sigmas are this many times the detection's.
    reinit_after : int
        Restart after this many consecutive steps whose detections were all rejected.
    reconcile_after : int
        When estimates I and II disagree beyond ``gate_chi2`` (their combined covariance) for this
        many consecutive steps, the less certain one (larger orientation covariance trace)
        restarts from the other (:func:`tmpl.estimation.run.reconcile`); 0 never.
    kappa : float
        UKF sigma-point spread.
    mean_tol, mean_max_iter :
        Intrinsic quaternion mean: convergence tolerance (rad) and iteration cap.
    consensus_dof : float
        The fused estimate is the robust fusion of every fixed camera's own estimate and estimate II,
        each a Student-t source with this many degrees of freedom (> 2: its covariance is finite;
        :func:`tmpl.estimation.fusion.robust_fuse`); the estimators' reconciliation compares
        estimate II with the fixed cameras' robust fusion alone.  ``inf``: the paper's
        inverse-covariance fusion of estimates I and II (and estimate I in the reconciliation).
        3 chosen on two bracket cells (seeds 1, 2: one fixed camera 9-10 degrees off, fitting its
        image); 2.5 and 4 gave alike.
    persistent_share : float
        The share of a fixed camera's measurement covariance that persists from step to step
        (added to its own filter's covariance: :meth:`BaseEstimator.camera_estimates`): 1 counts
        the workspace's sigmas as wholly persistent (their calibration counts a camera's bias in
        full), 0 as white noise, the paper's model.  0.5 chosen with ``consensus_dof``.
    joint_stale_after : int
        A joint measurement's filter stands for the cameras it covers (in the fusion's sources,
        :meth:`BaseEstimator.camera_estimates`) until this many steps passed without one accepted;
        then those cameras' own filters do again.
    """

    gate_chi2: float = CHI2_6_999
    score_exponent: float = 1.0
    significance_ref: float = 20.0
    significance_floor: float = 2.0
    significance_exponent: float = 1.0
    init_scale: float = 10.0
    reinit_after: int = 5
    reconcile_after: int = 5
    kappa: float = 1.0
    mean_tol: float = 1e-12
    mean_max_iter: int = 30
    consensus_dof: float = 3.0
    persistent_share: float = 0.5
    joint_stale_after: int = 10

    def __post_init__(self):
        # NaN fails every comparison, so each check is written to fail for it.
        if not self.gate_chi2 > 0:
            raise ValueError(f"gate_chi2: expected > 0 (inf disables gating), got {self.gate_chi2!r}")
        for name in ("score_exponent", "significance_exponent"):
            if not 0.0 <= getattr(self, name) <= 4.0:
                raise ValueError(f"{name}: expected 0..4, got {getattr(self, name)!r}")
        if not (0.0 < self.significance_floor <= self.significance_ref < float("inf")):
            raise ValueError(f"significance_floor, significance_ref: expected 0 < floor <= ref < inf, "
                             f"got {self.significance_floor!r}, {self.significance_ref!r}")
        if not self.consensus_dof > 2:
            raise ValueError(f"consensus_dof: expected > 2 (inf: the paper's Gaussian fusion), got {self.consensus_dof!r}")
        if not 0.0 <= self.persistent_share < float("inf"):
            raise ValueError(f"persistent_share: expected a finite number >= 0, got {self.persistent_share!r}")
        if not (isinstance(self.joint_stale_after, (int, np.integer)) and self.joint_stale_after >= 0):
            raise ValueError(f"joint_stale_after: expected an integer >= 0, got {self.joint_stale_after!r}")
        if not (self.init_scale >= 1.0 and self.init_scale < float("inf")):
            raise ValueError(f"init_scale: expected a finite number >= 1, got {self.init_scale!r}")


class _PoseFilter:
    """Position KF + orientation UKF with gating and (re)initialisation."""

    def __init__(self, params):
        self.params = params
        self.kf = None
        self.ukf = None
        self.rejected_steps = 0
        self.n_rejected = 0
        self.generation = 0   # counts restarts (reset, and the (re)initialisations through it)

    @property
    def ready(self):
        return self.kf is not None

    def estimate(self):
        if not self.ready:
            return None
        return PoseEstimate(self.kf.x.copy(), self.ukf.q.copy(), self.kf.P.copy(), self.ukf.P.copy())

    def _init(self, z):
        t, q, R_t, R_v = z
        s2 = self.params.init_scale ** 2
        self.reset(PoseEstimate(t, q, s2 * R_t, s2 * R_v))

    def reset(self, est):
        """Restart from a pose estimate (PoseEstimate in this filter's frame)."""
        p = self.params
        self.kf = KalmanFilter(np.array(est.t, float), np.array(est.P_t, float))
        self.ukf = QuatUKF(np.array(est.q, float), np.array(est.P_v, float), p.kappa, p.mean_tol, p.mean_max_iter)
        self.rejected_steps = 0
        self.generation += 1

    def predict(self, R_u, t_u, Q_t, Q_v):
        """Motion ``p -> R_u p + t_u``, ``R -> R_u R`` plus process noise (eq. 7, 8, 12)."""
        if not self.ready:
            return
        self.kf.predict(R_u, t_u, Q_t)
        self.ukf.predict(None if R_u is None else q_from_R_s(R_u.ravel().tolist()), Q_v)

    def update(self, zs):
        """Gate and fuse measurements ``(t, q, R_t, R_v)`` in this filter's frame.

        Returns
        -------
        accepted : ndarray of bool, shape (m,)
        """
        if not zs:
            return np.zeros(0, bool)
        if not self.ready:
            self._init(zs[0])
        m = len(zs)
        z_t = np.array([z[0] for z in zs]).ravel()
        H = _stacked_identity(m)
        R_t = block_diag3([z[2] for z in zs])
        inno = self._innovations(zs, z_t, H, R_t)
        accepted = self._gate(*inno)
        if not accepted.any():
            self.rejected_steps += 1
            self.n_rejected += m
            if self.rejected_steps < self.params.reinit_after:
                return accepted
            self._init(zs[-1])
            inno = self._innovations(zs, z_t, H, R_t)
            accepted = self._gate(*inno)
        self.rejected_steps = 0
        self.n_rejected += int(m - accepted.sum())
        nu_t, S_t, nu_v, S_v, Pxz = inno
        if not accepted.all():
            rows = np.repeat(accepted, 3)
            keep = np.ix_(rows, rows)
            nu_t, S_t, H, R_t = nu_t[rows], S_t[keep], H[rows], R_t[keep]
            nu_v, S_v, Pxz = nu_v[rows], S_v[keep], Pxz[:, rows]
        self.kf.update_from(nu_t, S_t, H, R_t)
        self.ukf.update_from(nu_v, S_v, Pxz)
        return accepted

    def _innovations(self, zs, z_t, H, R_t):
        nu_t, S_t = self.kf.innovation(z_t, H, R_t)
        nu_v, S_v, Pxz = self.ukf.innovation([z[1] for z in zs], [z[3] for z in zs])
        return nu_t, S_t, nu_v, S_v, Pxz

    def distances(self, zs):
        """Squared Mahalanobis distances (6 dof) of measurements ``(t, q, R_t, R_v)`` from the current
        state, each on its own (the filter is not changed); ``inf`` before initialisation.

        Returns
        -------
        d2 : ndarray, shape (m,)
        """
        if not self.ready:
            return np.full(len(zs), np.inf)
        if not zs:
            return np.zeros(0)
        z_t = np.array([z[0] for z in zs]).ravel()
        return self._d2(*self._innovations(zs, z_t, _stacked_identity(len(zs)), block_diag3([z[2] for z in zs])))

    @staticmethod
    def distances_to(est, zs):
        """Squared Mahalanobis distances (6 dof) of measurements ``(t, q, R_t, R_v)`` from a pose
        estimate `est` (PoseEstimate in the same frame): ``dt^T (P_t + R_t)^-1 dt + dv^T (P_v +
        R_v)^-1 dv`` with ``dv = log(q_z q_est^-1)`` (the left perturbation).

        Returns
        -------
        d2 : ndarray, shape (m,)
        """
        q_inv = qconj_s(est.q.tolist())
        out = []
        for t, q, R_t, R_v in zs:
            dv = qlog_s(qmul_s(q, q_inv))
            out.append(mahalanobis3_s((t - est.t).tolist(), (est.P_t + R_t).ravel().tolist())
                       + mahalanobis3_s(dv, (est.P_v + R_v).ravel().tolist()))
        return np.array(out)

    def _gate(self, *inno):
        self.last_d2 = d2 = self._d2(*inno)
        return d2 <= self.params.gate_chi2

    @staticmethod
    def _d2(nu_t, S_t, nu_v, S_v, Pxz):
        """Per detection: position and orientation squared Mahalanobis distances (3 + 3 dof) from
        the diagonal blocks of the stacked innovation covariances."""
        y_t, y_v = nu_t.tolist(), nu_v.tolist()
        d2 = []
        for j in range(0, len(y_t), 3):
            b = slice(j, j + 3)
            d2.append(mahalanobis3_s(y_t[b], S_t[b, b].ravel().tolist())
                      + mahalanobis3_s(y_v[b], S_v[b, b].ravel().tolist()))
        return np.array(d2)


_H = {}


def _stacked_identity(m):
    """H = [I; I; ...] (3m, 3): every camera measures the position itself."""
    if m not in _H:
        _H[m] = np.tile(np.eye(3), (m, 1))
    return _H[m]


class _Frame:
    """Where a camera's measurements go: the camera's pose in the estimator's frame (None for the
    estimator's own frame) and its noise covariances at the reference distance, rotated into it
    (``R diag(sigma^2) R^T``; distance and score scale them by one factor)."""

    def __init__(self, spec, T_frame_cam=None):
        self.R = self.t = self.q = None
        self.C_t, self.C_v = np.diag(spec.sigma_t ** 2), np.diag(spec.sigma_v ** 2)
        # The noise scale may shrink a sigma at most to MIN_SIGMA: a covariance of 1e-30 m^2 would
        # make the filters' matrices numerically singular, and no camera measures beyond 1 um/1 urad.
        self.s2_min = (MIN_SIGMA / min(spec.sigma_t.min(), spec.sigma_v.min())) ** 2
        if T_frame_cam is not None:
            self.R, self.t = T_frame_cam[:3, :3], T_frame_cam[:3, 3]
            self.q = q_from_R_s(self.R.ravel().tolist())
            self.C_t = symmetrize(self.R @ self.C_t @ self.R.T)
            self.C_v = symmetrize(self.R @ self.C_v @ self.R.T)


def noise_factor(det, workspace, params):
    """The factor on a camera's reference sigmas for one detection (the noise law; module notes).

    Parameters
    ----------
    det : Measurement
    workspace : tmpl.workspace.Workspace
    params : EstimatorParams

    Returns
    -------
    float
        ``(z / reference_m) ** exponent * quality``; quality from the significance where known,
        else from the score.
    """
    scale = workspace.noise_scale(det.t_cam_obj[2])
    sig = det.significance
    if sig == sig:  # known (not NaN)
        if params.significance_exponent:
            scale *= (params.significance_ref / max(sig, params.significance_floor)) ** params.significance_exponent
    elif params.score_exponent:
        scale *= (100.0 / max(det.score, 1.0)) ** params.score_exponent
    return scale


def _turn(f, S):
    """Turn the part a _PoseFilter holds by ``S = T_obj_obj`` (its own frame): ``T <- T @ S``,
    covariances kept (a left perturbation is unchanged by a turn on the right)."""
    from ..frames import quat_from_matrix

    e = f.estimate()
    if e is not None:
        T = e.T @ S
        f.reset(PoseEstimate(T[:3, 3], quat_from_matrix(T[:3, :3]), e.P_t, e.P_v))


def _measurement(det, frame, workspace, params):
    """A detection mapped into the estimator's frame with its covariances ``(t, q, R_t, R_v)``."""
    scale = noise_factor(det, workspace, params)
    s2 = max(scale * scale, frame.s2_min)
    q = q_from_R_s(det.R_cam_obj.ravel().tolist())
    if frame.R is None:
        return det.t_cam_obj, q, frame.C_t * s2, frame.C_v * s2
    return frame.R @ det.t_cam_obj + frame.t, qmul_s(frame.q, q), frame.C_t * s2, frame.C_v * s2


def _rank(d):
    """Detections with a significance rank by it (the detector's order), before any without; then by score."""
    return (d.significance == d.significance, d.significance if d.significance == d.significance else 0.0, d.score)


def _best_per_camera(detections, names, obj):
    from ..errors import InputError

    if not isinstance(detections, (list, tuple)) or not all(isinstance(d, Measurement) for d in detections):
        raise InputError(f"estimator: detections: expected a list of Measurement, got {type(detections).__name__}"
                         + (f" of {', '.join(sorted({type(d).__name__ for d in detections}))}"
                            if isinstance(detections, (list, tuple)) else ""))
    best = {}
    for d in detections:
        if d.camera in names and (obj is None or d.object == obj):
            if d.camera not in best or _rank(d) > _rank(best[d.camera]):
                best[d.camera] = d
    return [best[n] for n in names if n in best]


class BaseEstimator:
    """Estimator I: ``T_base_obj`` from the fixed cameras, stacked (eq. 5), random walk (eq. 8, 13).

    Parameters
    ----------
    workspace : tmpl.workspace.Workspace
    params : EstimatorParams
    obj : str, optional
        Only detections of this object are used.
    """

    def __init__(self, workspace, params=EstimatorParams(), obj=None):
        _check_estimator_args(workspace, params)
        self.ws, self.params, self.obj = workspace, params, obj
        self.filter = _PoseFilter(params)
        self.Q_t = np.diag(workspace.process_base_t ** 2)
        self.Q_v = np.diag(workspace.process_base_v ** 2)
        self.names = workspace.fixed
        self.frames = {n: _Frame(workspace.cameras[n], workspace.cameras[n].T_base_cam) for n in self.names}
        # Per fixed camera, a filter of its own over the measurements of it that the gate accepted,
        # and that camera's last accepted measurement covariances (camera_estimates).
        self.cams, self._R = {}, {}
        # The joint measurements' own filter: [cameras covered, filter, last accepted covariances
        # (R_t, R_v), steps since one was accepted], or None.
        self.joint = None
        self._cam_params = replace(params, gate_chi2=float("inf"))
        self._gen = self.filter.generation

    def step(self, step):
        """Predict, then update with this step's fixed-camera detections (or its joint
        measurement); returns PoseEstimate or None."""
        self.predict(step)
        self.update(step.detections, step.joint)
        return self.filter.estimate()

    def predict(self, step=None):
        """The random walk's prediction (eq. 8, 12)."""
        self.filter.predict(None, None, self.Q_t, self.Q_v)
        for f in self.cams.values():
            f.predict(None, None, self.Q_t, self.Q_v)
        if self.joint is not None:
            self.joint[1].predict(None, None, self.Q_t, self.Q_v)
            self.joint[3] += 1

    def update(self, detections, joint=None):
        """Update with the best detection per fixed camera (list of Measurement), or with `joint`
        (a :class:`~.types.JointMeasurement` of the tracked object: in their place); returns the
        cameras whose detection the gate accepted (with `joint`: the cameras it covers, or none)."""
        if joint is not None and (self.obj is None or joint.object == self.obj):
            return self._update_joint(joint)
        dets = _best_per_camera(detections, self.names, self.obj)
        zs = [self.measurement(d) for d in dets]
        accepted = self.filter.update(zs)
        self._sync()
        for d, z, a in zip(dets, zs, accepted):
            if a:
                f = self.cams.get(d.camera) or self.cams.setdefault(d.camera, _PoseFilter(self._cam_params))
                f.update([z])
                self._R[d.camera] = (z[2], z[3])
        return {d.camera for d, a in zip(dets, accepted) if a}

    @staticmethod
    def joint_measurement(joint):
        """A JointMeasurement as the filters' measurement ``(t, q, R_t, R_v)`` (base frame)."""
        return (np.asarray(joint.t_base_obj, float), np.array(q_from_R_s(np.asarray(joint.R_base_obj, float).ravel().tolist())),
                np.asarray(joint.P_t, float), np.asarray(joint.P_v, float))

    def _update_joint(self, joint):
        """The stacked filter and the joint filter updated with a joint measurement (gated)."""
        z = self.joint_measurement(joint)
        accepted = self.filter.update([z])
        self._sync()
        if not accepted[0]:
            return set()
        cams = tuple(joint.cameras)
        if self.joint is None or self.joint[0] != cams:
            self.joint = [cams, _PoseFilter(self._cam_params), None, 0]
        self.joint[1].update([z])
        self.joint[2], self.joint[3] = (z[2], z[3]), 0
        return set(cams)

    def _sync(self):
        """Drop the per-camera filters (and the joint one) once the stacked one restarted
        (reinitialised, or reset by the reconciliation): they restart from their next accepted
        measurements."""
        if self.filter.generation != self._gen:
            self.cams.clear()
            self._R.clear()
            self.joint = None
            self._gen = self.filter.generation

    def turn(self, S):
        """Turn the part held by the stacked filter and every camera's filter by ``S = T_obj_obj``."""
        for f in [self.filter, *self.cams.values(), *([self.joint[1]] if self.joint else [])]:
            _turn(f, S)
        self._gen = self.filter.generation

    def consensus(self):
        """Estimate I with an honest covariance: the robust fusion of the fixed cameras' own
        estimates (:meth:`camera_estimates`, :func:`tmpl.estimation.fusion.robust_fuse`), or the
        stacked filter's estimate with ``consensus_dof`` inf or before any camera has one; None
        before any estimate."""
        from .fusion import robust_fuse

        srcs = self.camera_estimates() if np.isfinite(self.params.consensus_dof) else []
        return robust_fuse(srcs, self.params.consensus_dof) if srcs else self.filter.estimate()

    def camera_estimates(self):
        """Each fixed camera's own estimate of ``T_base_obj`` with its persistent error (the sources
        of the fusion, :func:`tmpl.estimation.fusion.robust_fuse`).

        A fixed camera looks at a part at rest from one place: its error (a template's
        quantisation, a refinement's false minimum) repeats from step to step and does not
        average out, which its filter, counting every step as new, cannot know.  So its
        covariance gets ``persistent_share`` times its last accepted measurement's covariance
        (the workspace's sigmas, which count a camera's bias in full) added: a fixed camera
        never tells more than about one measurement's worth, however long it looks.  A joint
        measurement's filter, while fresh (``joint_stale_after``), stands for the cameras it
        covers, with its last measurement's covariance as the persistent part, first.

        Returns
        -------
        list of PoseEstimate
            In the base frame: the joint filter's first, then the workspace's camera order.
        """
        self._sync()
        b = self.params.persistent_share
        out, covered = [], ()
        j = self.joint
        if j is not None and j[1].ready and j[3] <= self.params.joint_stale_after:
            e = j[1].estimate()
            out.append(PoseEstimate(e.t, e.q, e.P_t + b * j[2][0], e.P_v + b * j[2][1]))
            covered = j[0]
        for n in self.names:
            if n not in covered and n in self.cams and self.cams[n].ready:
                e = self.cams[n].estimate()
                R_t, R_v = self._R[n]
                out.append(PoseEstimate(e.t, e.q, e.P_t + b * R_t, e.P_v + b * R_v))
        return out

    def measurement(self, det):
        """A fixed camera's Measurement in the base frame with its covariances ``(t, q, R_t, R_v)``."""
        return _measurement(det, self.frames[det.camera], self.ws, self.params)

    def distances(self, detections, prior=None):
        """Squared Mahalanobis distance of each detection (of a fixed camera) from the prediction,
        or from `prior` (a PoseEstimate of ``T_base_obj``) where given."""
        zs = [self.measurement(d) for d in detections]
        return self.filter.distances(zs) if prior is None else _PoseFilter.distances_to(prior, zs)


class HandEstimator:
    """Estimator II: ``T_hand_obj`` in the moving eye-in-hand frame.

    Prediction with the camera displacement ``u_k = T_hand(k)_hand(k-1) = inv(T_base_hand(k)) @
    T_base_hand(k-1)`` (eq. 7, 12) and the arm's motion noise ``process.hand``; update with the
    eye-in-hand camera's detection.
    """

    def __init__(self, workspace, params=EstimatorParams(), obj=None):
        _check_estimator_args(workspace, params)
        self.ws, self.params, self.obj = workspace, params, obj
        self.filter = _PoseFilter(params)
        self.Q_t = np.diag(workspace.process_hand_t ** 2)
        self.Q_v = np.diag(workspace.process_hand_v ** 2)
        self.T_base_hand_prev = None
        self.names = [workspace.hand]
        self.frame = _Frame(workspace.cameras[workspace.hand])

    def step(self, step):
        """Returns the estimate of ``T_hand_obj`` at this step (PoseEstimate) or None."""
        self.predict(step)
        self.update(step.detections)
        return self.filter.estimate()

    def predict(self, step):
        """Predict with the displacement from the previous step's ``T_base_hand`` to `step`'s."""
        if step.T_base_hand is None:
            from ..errors import InputError

            raise InputError(f"step {step.k}: T_base_hand is required with an eye-in-hand camera")
        if self.T_base_hand_prev is not None:
            # u = inv(T_k) @ T_{k-1}: R_u = R_k^T R_{k-1}, t_u = R_k^T (t_{k-1} - t_k)
            Rk_T = step.T_base_hand[:3, :3].T
            R_u = Rk_T @ self.T_base_hand_prev[:3, :3]
            t_u = Rk_T @ (self.T_base_hand_prev[:3, 3] - step.T_base_hand[:3, 3])
            self.filter.predict(R_u, t_u, self.Q_t, self.Q_v)
        self.T_base_hand_prev = step.T_base_hand

    def update(self, detections):
        """Update with the eye-in-hand camera's best detection; returns the cameras accepted."""
        dets = _best_per_camera(detections, self.names, self.obj)
        accepted = self.filter.update([self.measurement(d) for d in dets])
        return {d.camera for d, a in zip(dets, accepted) if a}

    def measurement(self, det):
        """The eye-in-hand camera's Measurement with its covariances ``(t, q, R_t, R_v)``."""
        return _measurement(det, self.frame, self.ws, self.params)

    def distances(self, detections, prior=None):
        """Squared Mahalanobis distance of each detection from the prediction (hand frame), or from
        `prior` (a PoseEstimate of ``T_hand_obj``) where given."""
        zs = [self.measurement(d) for d in detections]
        return self.filter.distances(zs) if prior is None else _PoseFilter.distances_to(prior, zs)


def _check_estimator_args(workspace, params):
    """An estimator's arguments at the library's boundary (a dict for the workspace was an
    AttributeError inside)."""
    from ..errors import InputError
    from ..workspace import Workspace

    if not isinstance(workspace, Workspace):
        raise InputError(f"estimator: workspace: expected a Workspace (tmpl.workspace.load_workspace(path)), "
                         f"got {type(workspace).__name__}")
    if not isinstance(params, EstimatorParams):
        raise InputError(f"estimator: params: expected EstimatorParams, got {type(params).__name__}")
