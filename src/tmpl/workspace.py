"""The cell: cameras, their mounts and extrinsics, and the noise model (paper's Table I).

Read from the workspace JSON of ../shared/CONVENTIONS.md.  Every problem is an InputError naming
the file and the field.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .errors import InputError, read_json

__all__ = ["CameraSpec", "Workspace", "load_workspace", "workspace_from_dict", "WORKSPACE_FORMAT"]

WORKSPACE_FORMAT = 1
WORKSPACE_FORMATS = (1, 2)
"""Format 2 adds the optional ``kinematics`` entry (the arm's pose error); a workspace without it is
written as format 1, so files that do not use it stay readable by format-1 readers."""


@dataclass(frozen=True)
class CameraSpec:
    """One camera of the cell.

    Attributes
    ----------
    name : str
    mount : {'eye_in_hand', 'fixed'}
    T_base_cam : ndarray, shape (4, 4) or None
        Fixed cameras only.
    sigma_t : ndarray, shape (3,)
        Position measurement std (m) per camera axis at ``reference_m``.
    sigma_v : ndarray, shape (3,)
        Orientation measurement std (rad) per camera axis at ``reference_m``.
    camera : dict or None
        Optional camera.json fields, for the pipeline that detects as it goes.
    """

    name: str
    mount: str
    T_base_cam: np.ndarray | None
    sigma_t: np.ndarray
    sigma_v: np.ndarray
    camera: dict | None = None


@dataclass(frozen=True)
class Workspace:
    """Cameras and noise model.

    Attributes
    ----------
    cameras : dict of str -> CameraSpec
    process_hand_t, process_hand_v : ndarray, shape (3,)
        Std per step (m, rad) of the arm's motion, in the hand frame (estimator II).
    process_base_t, process_base_v : ndarray, shape (3,)
        Std per step (m, rad) of the base-frame random walk (estimator I).
    reference_m, exponent : float
        Measurement sigmas hold at ``reference_m`` and scale as ``(z / reference_m) ** exponent``.
    kinematics_t, kinematics_v : ndarray, shape (3,)
        Std (m, rad) of the arm's forward kinematics ``T_base_hand`` against the true pose, in the
        hand frame (``T_true = T_reported @ exp(error)``): the uncertainty estimate II takes on
        when it is mapped into the base frame (:func:`tmpl.estimation.fusion.to_base`).  Zero:
        exact kinematics (format 1).
    """

    cameras: dict
    process_hand_t: np.ndarray
    process_hand_v: np.ndarray
    process_base_t: np.ndarray
    process_base_v: np.ndarray
    reference_m: float = 1.0
    exponent: float = 1.0
    source: str = field(default="workspace", compare=False)
    kinematics_t: np.ndarray = field(default_factory=lambda: np.zeros(3))
    kinematics_v: np.ndarray = field(default_factory=lambda: np.zeros(3))

    @property
    def hand(self):
        """The eye-in-hand camera's name, or None."""
        return next((n for n, c in self.cameras.items() if c.mount == "eye_in_hand"), None)

    @property
    def fixed(self):
        """Names of the fixed cameras, in file order."""
        return [n for n, c in self.cameras.items() if c.mount == "fixed"]

    def camera(self, name, default=None):
        """Camera `name`'s intrinsics (:class:`tmpl.camera.Camera`) from its ``camera`` fields, else `default`."""
        c = self.cameras[name].camera
        if c is None:
            return default
        from .camera import Camera

        try:
            return Camera(float(c["fx"]), float(c["fy"]), float(c["cx"]), float(c["cy"]), int(c["width"]),
                          int(c["height"]))
        except (KeyError, TypeError, ValueError) as e:
            raise InputError(f"{self.source}: cameras.{name}.camera: expected fx, fy, cx, cy, width, height ({e})") from None

    def noise_scale(self, z):
        """The factor ``(z / reference_m) ** exponent`` for a measured depth z (m)."""
        return (max(float(z), 1e-6) / self.reference_m) ** self.exponent

    def to_dict(self):
        """The workspace JSON object."""
        cams = {}
        for n, c in self.cameras.items():
            d = {"mount": c.mount, "sigma_t": c.sigma_t.tolist(), "sigma_v": c.sigma_v.tolist()}
            if c.T_base_cam is not None:
                d["T_base_cam"] = c.T_base_cam.tolist()
            if c.camera is not None:
                d["camera"] = c.camera
            cams[n] = d
        out = {"format": WORKSPACE_FORMAT, "cameras": cams,
               "process": {"hand": {"sigma_t": self.process_hand_t.tolist(), "sigma_v": self.process_hand_v.tolist()},
                           "base": {"sigma_t": self.process_base_t.tolist(), "sigma_v": self.process_base_v.tolist()}},
               "noise_distance": {"reference_m": self.reference_m, "exponent": self.exponent}}
        if np.any(self.kinematics_t) or np.any(self.kinematics_v):
            out["format"] = 2
            out["kinematics"] = {"sigma_t": self.kinematics_t.tolist(), "sigma_v": self.kinematics_v.tolist()}
        return out


MAX_SIGMA_T_M = 100.0
MAX_SIGMA_V_RAD = math.pi
MIN_MEASUREMENT_SIGMA = 1e-6
"""A measurement sigma below 1 micrometre / microradian would make its covariance numerically singular."""


def _sigmas(obj, key, where, lo):
    """3 sigmas in [lo, max] (m for sigma_t, rad for sigma_v)."""
    from .checks import finite_array

    if key not in obj:
        raise InputError(f"{where}: missing '{key}'")
    a = finite_array(obj[key], (3,), f"{where}.{key}")
    hi = MAX_SIGMA_T_M if key == "sigma_t" else MAX_SIGMA_V_RAD
    if np.any(a < lo) or np.any(a > hi):
        raise InputError(f"{where}.{key}: expected 3 numbers in [{lo:g}, {hi:g}] "
                         f"({'m' if key == 'sigma_t' else 'rad'}), got {a.tolist()}")
    return a


def _camera_spec(name, c, where):
    from .camera import camera_from_dict
    from .checks import mapping, rigid

    mapping(c, where)
    mount = c.get("mount")
    if mount not in ("eye_in_hand", "fixed"):
        raise InputError(f"{where}.mount: expected 'eye_in_hand' or 'fixed', got {mount!r}")
    T = None
    if mount == "fixed":
        if "T_base_cam" not in c:
            raise InputError(f"{where}: a fixed camera needs T_base_cam")
        T = rigid(c["T_base_cam"], f"{where}.T_base_cam", 1e-6)
    cam = c.get("camera")
    if cam is not None:
        camera_from_dict(cam, f"{where}.camera")
    lo = MIN_MEASUREMENT_SIGMA
    return CameraSpec(name, mount, T, _sigmas(c, "sigma_t", where, lo), _sigmas(c, "sigma_v", where, lo), cam)


def workspace_from_dict(data, source="workspace"):
    """Validate a workspace JSON object.

    Types are checked field by field (an object where an object belongs, numbers where numbers
    belong); measurement sigmas lie in [1e-6, 100] m and [1e-6, pi] rad, process sigmas in
    [0, 100] m and [0, pi] rad; ``reference_m`` in [0.001, 1000]; ``exponent`` in [0, 4].

    Raises
    ------
    InputError
        Naming `source` and the offending field.
    """
    from .checks import mapping, number

    mapping(data, source)
    fmt = data.get("format")
    if fmt not in WORKSPACE_FORMATS or isinstance(fmt, bool):
        raise InputError(f"{source}: unknown workspace format {fmt!r} (expected 1 or 2)")
    cams = data.get("cameras")
    if not isinstance(cams, dict) or not cams:
        raise InputError(f"{source}: 'cameras' must be a non-empty object")
    for name in cams:  # a name is how every message, measurement and option names the camera
        if not name.strip() or not name.isprintable():
            raise InputError(f"{source}: cameras: {name!r} is not a camera name (empty, blank or with control "
                             f"characters)")
    out = {name: _camera_spec(name, c, f"{source}: cameras.{name}") for name, c in cams.items()}
    if sum(c.mount == "eye_in_hand" for c in out.values()) > 1:
        raise InputError(f"{source}: at most one eye_in_hand camera, got "
                         f"{[n for n, c in out.items() if c.mount == 'eye_in_hand']}")
    proc = data.get("process", {})
    if not isinstance(proc, dict) or "hand" not in proc or "base" not in proc:
        raise InputError(f"{source}: 'process' needs 'hand' and 'base' entries")
    ph = mapping(proc["hand"], f"{source}: process.hand")
    pb = mapping(proc["base"], f"{source}: process.base")
    nd = mapping(data.get("noise_distance", {"reference_m": 1.0, "exponent": 1.0}), f"{source}: noise_distance")
    ref = number(nd.get("reference_m", 1.0), f"{source}: noise_distance.reference_m", 1e-3, 1e3)
    exp = number(nd.get("exponent", 1.0), f"{source}: noise_distance.exponent", 0.0, 4.0)
    kin = {"sigma_t": [0.0] * 3, "sigma_v": [0.0] * 3}
    if fmt == 2 and "kinematics" in data:
        kin = mapping(data["kinematics"], f"{source}: kinematics")
    elif "kinematics" in data:
        raise InputError(f"{source}: 'kinematics' needs workspace format 2, got format {fmt}")
    return Workspace(out, _sigmas(ph, "sigma_t", f"{source}: process.hand", 0.0),
                     _sigmas(ph, "sigma_v", f"{source}: process.hand", 0.0),
                     _sigmas(pb, "sigma_t", f"{source}: process.base", 0.0),
                     _sigmas(pb, "sigma_v", f"{source}: process.base", 0.0),
                     ref, exp, source, _sigmas(kin, "sigma_t", f"{source}: kinematics", 0.0),
                     _sigmas(kin, "sigma_v", f"{source}: kinematics", 0.0))


def load_workspace(path):
    """Read and validate a workspace JSON file."""
    return workspace_from_dict(read_json(path, "workspace file"), str(path))
