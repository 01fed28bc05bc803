"""A tracked run against the recording's truth: the true poses, the part's symmetries and
near-symmetries, each camera's measurement errors, the noise calibration on them (the paper's
Table I), and ``tmpl track --truth``'s report (Table II beside the paper's, each camera's median
error beside the estimates', their NEES)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from ..errors import InputError
from ..estimation.estimators import EstimatorParams
from ..estimation.report import NEES_MEDIAN
from ..frames import invert_T, make_T, rotation_angle

__all__ = ["truth_poses", "part_symmetries", "near_symmetries", "camera_errors", "measurement_errors",
           "calibrate_noise", "PAPER_TABLE_II"]


def truth_poses(recording, obj):
    """The true ``T_base_obj`` per step (K, 4, 4) of part `obj` of a recording with truth.

    Raises
    ------
    InputError
        When the recording carries no truth for it.
    """
    if obj not in recording.objects:
        raise InputError(f"{recording.path}: --truth: part {obj!r} is not among the recording's objects "
                         f"({', '.join(recording.objects) or 'none'})")
    oid = recording.objects[obj]
    out = []
    for k in range(len(recording)):
        T = recording.truth(k, oid)
        if T is None:
            raise InputError(f"{recording.path}: --truth: no truth for {obj!r} at step {k} (scene_gt.json)")
        out.append(T)
    return np.array(out)


def part_symmetries(recording, obj):
    """The symmetry transformations of part `obj` of a recording, from its BOP ``models_info.json``.

    Returns
    -------
    S : ndarray, shape (n, 4, 4)
        ``T_obj_obj`` (m), the identity first (:func:`tmpl.dataset.metrics.symmetry_transforms`,
        continuous symmetries discretised as bop_toolkit does); the identity alone where the
        recording has no ``models/models_info.json``, or it lists no symmetry for the part (BOP: none).
    """
    from ..dataset.bop import read_models_info
    from ..dataset.metrics import symmetry_transforms

    path = recording.path / "models" / "models_info.json"
    info = read_models_info(path).get(recording.objects[obj]) if path.is_file() else None
    return np.eye(4)[None] if info is None else symmetry_transforms(info)


def near_symmetries(recording, obj, tol):
    """Turns ``T_obj_obj`` (n, 4, 4) that map part `obj`'s surface within `tol` diameters of itself,
    from the recording's model (``models/obj_NNNNNN.ply``, mm; :func:`tmpl.dataset.symmetry.find_symmetries`),
    the identity left out; none (shape (0, 4, 4)) without a model, or for `tol` 0."""
    from ..cad import load_part
    from ..dataset.symmetry import SymmetryParams, find_symmetries

    path = recording.path / "models" / f"obj_{recording.objects[obj]:06d}.ply"
    if not tol or not path.is_file():
        return np.zeros((0, 4, 4))
    part = load_part(path, "mm")
    return find_symmetries(part.mesh, part.diameter, SymmetryParams(tol=tol))[0]


def camera_errors(steps, recording, obj, steps_range=None, S=None):
    """Each camera's measurement errors against the recording's truth, per camera axis.

    Parameters
    ----------
    steps : list of Step
    recording : tmpl.recording.Recording
    obj : str
    steps_range : slice, optional
    S : ndarray, shape (n, 4, 4), optional
        The part's symmetries: each error against the equivalent true pose nearest to the measurement.

    Returns
    -------
    errors : dict of str -> list of (Measurement, ndarray (6,))
        Per camera, per measurement fed: ``t_meas - t_true`` (m) and ``log(R_meas R_true^T)`` (rad),
        both in the camera's axes (the left perturbation of CONVENTIONS.md).
    """
    from ..estimation.report import nearest_equivalent
    from ..frames import log_so3

    oid = recording.objects[obj]
    out = {}
    for s in steps if steps_range is None else steps[steps_range]:
        for m in s.detections:
            T = recording.truth_cam(m.camera, s.k, oid)
            if T is None:
                continue
            T = nearest_equivalent(m.R_cam_obj, T, S)
            out.setdefault(m.camera, []).append(
                (m, np.concatenate([m.t_cam_obj - T[:3, 3], log_so3(m.R_cam_obj @ T[:3, :3].T)])))
    return out


def measurement_errors(steps, recording, obj, steps_range=None, S=None):
    """Each camera's measurement errors against the recording's truth (modulo the symmetries `S`).

    Returns
    -------
    errors : dict of str -> ndarray, shape (n, 2)
        Per camera, per measurement fed: position error (m) and rotation error (rad).
    """
    return {n: np.array([(np.linalg.norm(e[:3]), np.linalg.norm(e[3:])) for _, e in v])
            for n, v in camera_errors(steps, recording, obj, steps_range, S).items()}


def calibrate_noise(steps, recording, obj, workspace, params=EstimatorParams(), steps_range=None, S=None, max_rho=0.9):
    """Each camera's measurement sigmas calibrated on a run with truth, as the paper calibrated its Table I.

    A camera's errors (:func:`camera_errors`) are divided by the noise law's factor
    (:func:`tmpl.estimation.estimators.noise_factor`: distance and significance); per camera axis,
    at ``reference_m``, the sigma is then ``sqrt(mean^2 + var * (1 + rho) / (1 - rho))``: the
    bias counts in full (a fixed camera errs the same way at every step), and the scatter about it
    by the variance of a mean of first-order autocorrelated errors (rho, the lag-1
    autocorrelation over consecutive measurements, clipped to [0, ``max_rho``]), since the filters
    average the measurements as if each were new: errors that persist for a few steps (the
    eye-in-hand camera's, rho about 0.75) are worth fewer measurements than they count.  The
    image-plane position and a fixed camera's rotation about its optical axis come out far sharper
    than the depth and the tilts, which a shared isotropic sigma cannot express.

    Returns
    -------
    workspace : tmpl.workspace.Workspace
        `workspace` with the cameras' ``sigma_t``/``sigma_v`` replaced (cameras without a
        measurement keep theirs), each at least ``MIN_MEASUREMENT_SIGMA``.
    counts : dict of str -> int
        Measurements per camera used.
    """
    from ..estimation.estimators import noise_factor
    from ..workspace import MIN_MEASUREMENT_SIGMA

    cams, counts = dict(workspace.cameras), {}
    for name, rows in camera_errors(steps, recording, obj, steps_range, S).items():
        r = np.array([e / noise_factor(m, workspace, params) for m, e in rows])
        mean = r.mean(axis=0)
        d = r - mean
        var = np.mean(d * d, axis=0)
        rho = np.clip(np.sum(d[1:] * d[:-1], axis=0) / np.maximum(np.sum(d * d, axis=0), 1e-300), 0.0, max_rho)
        sig = np.maximum(np.sqrt(mean ** 2 + var * (1 + rho) / (1 - rho)), MIN_MEASUREMENT_SIGMA)
        cams[name] = replace(cams[name], sigma_t=sig[:3], sigma_v=sig[3:])
        counts[name] = len(rows)
    return replace(workspace, cameras=cams, source=f"{workspace.source} (calibrated)"), counts


# Table II of Di Stefano et al. (their real Baxter system), rows as in tmpl.estimation.report.table_ii
PAPER_TABLE_II = {"std_base": np.array([0.008, 0.008, 0.01, 0.004, 0.006, 0.004]),
                  "std_hand": np.array([0.01, 0.009, 0.01, 0.004, 0.005, 0.004]),
                  "std_fused": np.array([0.007, 0.007, 0.008, 0.002, 0.004, 0.003]),
                  "mean_err_fused": np.array([0.006, 0.006, 0.007, 0.006, 0.005, 0.006])}


def _pose_errors(pairs, S=None):
    """Position (m) and rotation (rad) errors of ``(T_est, T_true)`` pairs (4, 4) each, every
    estimate against the true pose equivalent under `S` nearest to it; ``(n,)`` arrays each."""
    from ..estimation.report import nearest_equivalent

    ts, rs = [], []
    for T_est, T in pairs:
        T = nearest_equivalent(T_est[:3, :3], T, S)
        ts.append(np.linalg.norm(T_est[:3, 3] - T[:3, 3]))
        rs.append(rotation_angle(T_est[:3, :3], T[:3, :3]))
    return np.array(ts), np.array(rs)


def _nees_note(estimates, key, T_true, S=None):
    """``NEES median`` 6-dof, position, orientation of one estimate stream against the truth
    (:func:`tmpl.estimation.report.nees`), with the chi-square medians a consistent one has."""
    from ..estimation.report import nees

    e = nees(estimates, key, T_true, S)
    e = e[np.isfinite(e).all(axis=1)]
    if not len(e):
        return "no NEES"
    m6, m3 = NEES_MEDIAN
    return (f"NEES median {np.median(e.sum(axis=1)):.1f}, position {np.median(e[:, 0]):.1f}, orientation "
            f"{np.median(e[:, 1]):.1f}; consistent: {m6:.1f}, {m3:.1f}, {m3:.1f}")


def _error_summary(run, rec, obj, T_true, S=None, twins=()):
    """Median measurement error per camera beside the fused estimate's, over the last half; with
    near-symmetric twins, the fused error modulo them too (a diagnostic: a twin is not right).

    A camera tracked by refinement at some steps (``TrackParams.follow``: ``run.followed``) gets a
    second line over its searched measurements alone: a followed one starts from the prediction,
    to which it may stay close, so its error is not wholly the camera's own."""
    half = len(run.steps) // 2
    errs = measurement_errors(run.steps, rec, obj, slice(half, None), S)
    followed = list(getattr(run, "followed", None) or [{}] * len(run.steps))
    searched = measurement_errors([replace(s, detections=[m for m in s.detections if m.camera not in f])
                                   for s, f in zip(run.steps, followed)], rec, obj, slice(half, None), S)
    lines = [f"last half (steps {half}-{len(run.steps) - 1}): median error position (mm), rotation (deg)"]

    def line(label, ts, rs, note):
        lines.append(f"  {label:<24}{1000 * np.median(ts):8.1f} {np.rad2deg(np.median(rs)):8.2f}   {note}")

    for name, e in errs.items():
        line(name + " measurements", e[:, 0], e[:, 1], f"({len(e)} fed)")
        e_s = searched.get(name, np.zeros((0, 2)))
        if 0 < len(e_s) < len(e):
            line(name + " searched only", e_s[:, 0], e_s[:, 1], f"({len(e_s)} of them; the others followed)")
    # A camera's own error is against its true T_cam_obj.  Mapped into the base frame, where every
    # estimate is scored, the eye-in-hand camera's measurements also carry the arm's kinematic error.
    joint = [(s.joint, T) for s, T in zip(run.steps[half:], T_true[half:]) if s.joint is not None and T is not None]
    if joint:
        from ..estimation.report import nearest_equivalent
        from ..frames import log_so3

        ts, rs = _pose_errors(((make_T(j.R_base_obj, j.t_base_obj), T) for j, T in joint), S)
        nees = []
        for j, T in joint:
            T = nearest_equivalent(j.R_base_obj, T, S)
            dt, dv = j.t_base_obj - T[:3, 3], log_so3(j.R_base_obj @ T[:3, :3].T)
            nees.append(dt @ np.linalg.solve(j.P_t, dt) + dv @ np.linalg.solve(j.P_v, dv))
        line("joint measurements", ts, rs, f"({len(joint)} fed, {'+'.join(joint[0][0].cameras)}; "
             f"NEES median {np.median(nees):.1f}, {NEES_MEDIAN[0]:.1f} if consistent)")
    for name, cam in rec.cameras.items():
        if cam.moves:
            ts, rs = _pose_errors((invert_T(rec.T_cam_base(name, s.k)) @ make_T(m.R_cam_obj, m.t_cam_obj), T)
                                  for s, T in zip(run.steps[half:], T_true[half:]) if T is not None
                                  for m in s.detections if m.camera == name and m.object == obj)
            if len(ts):
                line(name + " in the base frame", ts, rs, "(through the reported kinematics)")
    for key, label in (("base", "estimate I (base)"), ("hand", "estimate II (hand)"), ("fused", "fused")):
        ts, rs = _pose_errors((getattr(est, key).T, T) for est, T in zip(run.estimates[half:], T_true[half:])
                              if getattr(est, key) is not None)
        if len(ts):
            line(label, ts, rs, f"(max {1000 * np.max(ts):.1f} mm, {np.rad2deg(np.max(rs)):.2f} deg; "
                                f"{_nees_note(run.estimates[half:], key, T_true[half:], S)})")
    if len(twins):
        near = np.concatenate([np.eye(4)[None] if S is None else S, twins])
        ts, rs = _pose_errors(((est.fused.T, T) for est, T in zip(run.estimates[half:], T_true[half:])
                               if est.fused is not None), near)
        if len(ts):
            line("fused modulo twins", ts, rs, f"(a diagnostic: the {len(twins)} near-symmetric twins forgiven)")
    return "\n".join(lines)
