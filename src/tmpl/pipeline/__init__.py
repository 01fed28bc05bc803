"""Where detection and estimation meet: the paper's system (its Fig. 3) for a live cell or a recording.

One module per part, data flowing one way (each imports only those before it):

- :mod:`~tmpl.pipeline.joint`: refinements against several cameras at once (the joint measurement,
  the near-symmetric twins' tests);
- :mod:`~tmpl.pipeline.tracker`: :class:`TrackParams`, :class:`Tracker` (one step: prediction,
  detection or tracking by refinement, the choice of each camera's measurement, the joint
  measurement, update, fusion; its module notes tell how) and the detection->measurement seam;
- :mod:`~tmpl.pipeline.truth`: a run against the recording's truth (errors, noise calibration,
  the report's lines);
- :mod:`~tmpl.pipeline.run`: a recording tracked (:func:`track_recording`) and ``tmpl track``
  (:func:`track_command`).

Every public name is importable from ``tmpl.pipeline``.
"""

from .joint import joint_refine, joint_refine_params, refit_gains, twin_gains
from .run import TrackResult, TrackRun, set_threads, track_command, track_recording, tracking_detect_params
from .tracker import Tracker, TrackParams, TrackStep, detection_pose, to_measurement
from .truth import calibrate_noise, camera_errors, measurement_errors, near_symmetries, part_symmetries, truth_poses

__all__ = ["TrackParams", "Tracker", "joint_refine", "joint_refine_params", "TrackStep", "TrackRun", "TrackResult",
           "detection_pose", "to_measurement", "track_command", "tracking_detect_params", "track_recording",
           "set_threads", "measurement_errors", "camera_errors", "calibrate_noise", "part_symmetries",
           "near_symmetries", "refit_gains", "truth_poses", "twin_gains"]
