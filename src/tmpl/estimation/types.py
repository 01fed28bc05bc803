"""The seam between detection and estimation, typed: what goes into the estimators and what comes out.

- :class:`Measurement`   one detection of the tracked object by one camera (``T_<camera>_obj``, its
                         score and significance)
- :class:`JointMeasurement` one pose of the tracked object in the base frame refined against several
                         fixed cameras' images at once, with its covariance
- :class:`Step`          one time step: the arm's ``T_base_hand`` and every camera's measurements
- :class:`PoseEstimate`  a pose with its covariances, in one frame
- :class:`StepEstimate`  the three estimates of ``T_base_obj`` at one step (I, II, fused)

The file formats that carry them (measurements and estimates JSONL) are read and written by
:mod:`tmpl.formats`; nothing here does I/O or imports detection.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..frames import quat_to_matrix

__all__ = ["Measurement", "JointMeasurement", "Step", "PoseEstimate", "StepEstimate"]


@dataclass
class Measurement:
    """One detection of the tracked object by one camera at one step.

    Attributes
    ----------
    camera : str
    object : str
    score : float
        0-100.
    R_cam_obj : ndarray, shape (3, 3)
    t_cam_obj : ndarray, shape (3,)
        ``T_<camera>_obj``; metres.
    significance : float
        Standard deviations above chance (:func:`tmpl.detect.significance`); NaN where unknown
        (the estimators then weigh the detection by its score).
    """

    camera: str
    object: str
    score: float
    R_cam_obj: np.ndarray
    t_cam_obj: np.ndarray
    significance: float = float("nan")

    def __post_init__(self):
        """Checked at the library's boundary (a NaN rotation was a LinAlgError inside the UKF, a
        translation of 2 values an IndexError, a list for R an AttributeError); R and t become
        float64.  The common case costs a few microseconds; a bad field is named by :meth:`_refuse`."""
        R = np.asarray(self.R_cam_obj, dtype=float)
        t = np.asarray(self.t_cam_obj, dtype=float)
        score, sig = self.score, self.significance
        if (R.shape != (3, 3) or t.shape != (3,) or type(self.camera) is not str or type(self.object) is not str
                or not isinstance(score, (int, float, np.floating, np.integer)) or isinstance(score, (bool, np.bool_))
                or not 0.0 <= score <= 100.0  # NaN fails too
                or not isinstance(sig, (int, float, np.floating, np.integer)) or isinstance(sig, (bool, np.bool_))
                or sig in (float("inf"), float("-inf"))
                or not np.isfinite(R).all() or not np.isfinite(t).all()
                or np.abs(R @ R.T - _I3).max() > 1e-4 or _det3(R) < 0):
            self._refuse()
        self.R_cam_obj, self.t_cam_obj, self.score = R, t, float(score)

    def _refuse(self):
        """Raise the InputError that names the bad field."""
        from ..checks import finite_array, number
        from ..errors import InputError

        where = f"measurement of camera {self.camera!r}"
        if not isinstance(self.camera, str) or not isinstance(self.object, str):
            raise InputError(f"{where}: camera and object must be names (str), got {self.camera!r}, {self.object!r}")
        number(self.score, f"{where}: score", 0.0, 100.0)
        R = finite_array(self.R_cam_obj, (3, 3), f"{where}: R_cam_obj")
        finite_array(self.t_cam_obj, (3,), f"{where}: t_cam_obj")
        if not (isinstance(self.significance, float) and np.isnan(self.significance)):
            number(self.significance, f"{where}: significance")
        if np.abs(R @ R.T - _I3).max() > 1e-4 or _det3(R) < 0:
            raise InputError(f"{where}: R_cam_obj is not a rotation")
        raise InputError(f"{where}: bad fields")  # pragma: no cover - every failing test above names one


_I3 = np.eye(3)


def _det3(R):
    (a, b, c), (d, e, f), (g, h, i) = R.tolist()
    return a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)


@dataclass
class JointMeasurement:
    """One pose of the tracked object refined against several fixed cameras' images together.

    The cameras' own measurements of that step stay beside it (what each camera alone saw), but
    estimator I takes this one in their place (:meth:`tmpl.estimation.estimators.BaseEstimator.update`):
    it comes from the same images, and counting both would count them twice.

    Attributes
    ----------
    cameras : tuple of str
        The fixed cameras whose images it was refined against.
    object : str
    R_base_obj : ndarray, shape (3, 3)
    t_base_obj : ndarray, shape (3,)
        ``T_base_obj``; metres.
    P_t : ndarray, shape (3, 3)
        Position covariance (m^2, base frame).
    P_v : ndarray, shape (3, 3)
        Orientation covariance (rad^2, left-perturbation rotation vector in the base frame).
    """

    cameras: tuple
    object: str
    R_base_obj: np.ndarray
    t_base_obj: np.ndarray
    P_t: np.ndarray
    P_v: np.ndarray


@dataclass
class Step:
    """One time step of a measurements file.

    Attributes
    ----------
    k : int
    stamp : float
        Seconds.
    T_base_hand : ndarray, shape (4, 4) or None
        The eye-in-hand camera's pose from forward kinematics.
    detections : list of Measurement
    twin : ndarray, shape (4, 4) or None
        ``T_obj_obj``: after this step's update both estimators hold the part turned by it (the
        tracker found, on the images, that a near-symmetric twin of the held pose is the right one;
        :func:`tmpl.estimation.run.turn_estimators`).  None: no turn.
    joint : JointMeasurement or None
        The fixed cameras' joint measurement of this step (estimator I takes it in place of their
        own measurements); None: none.
    """

    k: int
    stamp: float
    T_base_hand: np.ndarray | None
    detections: list = field(default_factory=list)
    twin: np.ndarray | None = None
    joint: JointMeasurement | None = None


@dataclass
class PoseEstimate:
    """A pose with its uncertainty, in one frame.

    Attributes
    ----------
    t : ndarray, shape (3,)
        Position (m).
    q : ndarray, shape (4,)
        Orientation (w, x, y, z), w >= 0.
    P_t : ndarray, shape (3, 3)
        m^2.
    P_v : ndarray, shape (3, 3)
        rad^2, left-perturbation rotation vector.
    """

    t: np.ndarray
    q: np.ndarray
    P_t: np.ndarray
    P_v: np.ndarray

    @property
    def T(self):
        """The pose as a 4x4 transform."""
        T = np.eye(4)
        T[:3, :3] = quat_to_matrix(self.q)
        T[:3, 3] = self.t
        return T

    def as_tuple(self):
        return self.t, self.q, self.P_t, self.P_v


@dataclass
class StepEstimate:
    """The three estimates of ``T_base_obj`` at one step (each a PoseEstimate or None)."""

    k: int
    stamp: float
    base: PoseEstimate | None
    hand: PoseEstimate | None
    fused: PoseEstimate | None

    def as_dict(self):
        return {key: (None if e is None else e.as_tuple())
                for key, e in (("base", self.base), ("hand", self.hand), ("fused", self.fused))}
