"""A multi-camera recording in the BOP layout (CONVENTIONS.md "Recording"): a lazy reader and a writer.

One BOP scene per camera, one image per time step ``k`` (= BOP ``im_id``); ``cam_R_w2c``,
``cam_t_w2c`` of step k are ``T_cam_base(k)`` in millimetres (for the eye-in-hand camera the arm's
forward kinematics, for a fixed camera its calibration), optional truth ``cam_R_m2c``, ``cam_t_m2c``
= ``T_cam_obj`` in ``scene_gt.json``.  Inside the library everything is metres.

:func:`open_recording` validates the layout (and, given a workspace, that both name the same
cameras and agree on the fixed cameras' extrinsics) and returns a :class:`Recording` whose images
are read from disk only when asked for: a long run never sits in memory.  :class:`RecordingWriter`
writes one into a temporary folder and moves it into place when complete (nothing is left behind
by a run that fails).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

from .camera import Camera
from .atomic import make_temporary_folder, remove_empty_folders, remove_temporary, replace_all
from .errors import InputError, read_json
from .frames import invert_T, make_T
from .images import read_image

__all__ = ["RECORDING_FORMAT", "Recording", "RecordingCamera", "open_recording", "RecordingWriter",
           "ImageUnavailable", "EXTRINSICS_TOL_M", "EXTRINSICS_TOL_RAD"]

RECORDING_FORMAT = 1
IMAGE_DIRS = ("rgb", "gray")
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif")
EXTRINSICS_TOL_M = 1e-3      # a fixed camera's extrinsics: recording vs workspace
EXTRINSICS_TOL_RAD = 1e-3


class ImageUnavailable(Exception):
    """A camera has no usable image at a step; ``str()`` names the file and why (one line)."""


@dataclass
class RecordingCamera:
    """One camera's scene of a recording.

    Attributes
    ----------
    name : str
    scene_id : int
    folder : pathlib.Path
    K : dict of int -> ndarray, shape (3, 3)
        Intrinsics per step (pixels).
    T_cam_base : dict of int -> ndarray, shape (4, 4)
        Per step, metres.
    gt : dict of int -> list of (obj_id, ndarray (4, 4))
        Truth ``T_cam_obj`` per step (metres); empty without ``scene_gt.json``.
    """

    name: str
    scene_id: int
    folder: Path
    K: dict
    T_cam_base: dict
    gt: dict

    def image_path(self, k):
        """The image file of step k, or None when there is none."""
        for sub in IMAGE_DIRS:
            for suf in IMAGE_SUFFIXES:
                p = self.folder / sub / f"{k:06d}{suf}"
                if p.is_file():
                    return p
        return None

    @cached_property
    def moves(self):
        """True when this camera's ``T_cam_base`` changes over the run (an eye-in-hand camera)."""
        Ts = list(self.T_cam_base.values())
        return any(not np.allclose(T, Ts[0], atol=1e-9) for T in Ts[1:])

    def expected_image_path(self, k):
        """Where step k's image would be (for messages)."""
        return self.folder / "rgb" / f"{k:06d}.png"


class Recording:
    """A validated recording; images are read on demand.

    Attributes
    ----------
    path : pathlib.Path
    cameras : dict of str -> RecordingCamera
        In recording.json's order.
    objects : dict of str -> int
        Object name -> BOP obj_id.
    stamps : ndarray, shape (K,)
        Seconds, one per step.
    """

    def __init__(self, path, cameras, objects, stamps):
        self.path, self.cameras, self.objects, self.stamps = Path(path), cameras, objects, np.asarray(stamps, float)
        self._sizes = {}     # camera name -> (width, height) of its first usable image

    def __len__(self):
        return len(self.stamps)

    def camera(self, name, k, image_shape):
        """The intrinsics of camera `name` at step k for an image of `image_shape` ``(H, W[, C])``."""
        return Camera.from_K(self.cameras[name].K[k], image_shape[1], image_shape[0])

    def T_cam_base(self, name, k):
        """``T_cam_base`` (4, 4) of camera `name` at step k (metres)."""
        return self.cameras[name].T_cam_base[k]

    def image(self, name, k):
        """Camera `name`'s image at step k as RGB (H, W, 3) or grey (H, W) uint8.

        Raises
        ------
        ImageUnavailable
            No image file for this step, one that cannot be read, or one that does not fit the camera:
            its principal point (step k's ``cam_K``) outside the image, or a size other than the
            camera's first usable image's (the message names the file).
        """
        cam = self.cameras[name]
        p = cam.image_path(k)
        if p is None:
            raise ImageUnavailable(f"{cam.expected_image_path(k)}: no image")
        try:
            img = read_image(p)
        except InputError as e:
            raise ImageUnavailable(str(e)) from None
        h, w = img.shape[:2]
        cx, cy = cam.K[k][0, 2], cam.K[k][1, 2]
        if not (0 <= cx <= w and 0 <= cy <= h):
            raise ImageUnavailable(f"{p}: a {w}x{h} image does not fit its camera (the principal point "
                                   f"({cx:.1f}, {cy:.1f}) of scene_camera.json is outside it)")
        first = self._sizes.setdefault(name, (w, h))
        if first != (w, h):
            raise ImageUnavailable(f"{p}: a {w}x{h} image where camera {name!r}'s images are {first[0]}x{first[1]}")
        return img

    @property
    def has_truth(self):
        return any(c.gt for c in self.cameras.values())

    def truth(self, k, obj_id):
        """The true ``T_base_obj`` (4, 4) of object `obj_id` at step k, or None.

        Taken from a fixed camera's truth where there is one (its extrinsics are a calibration),
        else from the eye-in-hand camera's (whose ``T_cam_base`` is the arm's kinematics and may
        carry the arm's error).
        """
        order = sorted(self.cameras.values(), key=lambda c: c.moves)
        for cam in order:
            for oid, T_cam_obj in cam.gt.get(k, []):
                if oid == obj_id:
                    return invert_T(cam.T_cam_base[k]) @ T_cam_obj
        return None

    def truth_cam(self, name, k, obj_id):
        """The true ``T_cam_obj`` of object `obj_id` in camera `name` at step k, or None."""
        return next((T for oid, T in self.cameras[name].gt.get(k, []) if oid == obj_id), None)

    def T_base_hand(self, name, k):
        """``T_base_cam`` of camera `name` at step k: for the eye-in-hand camera, ``T_base_hand``."""
        return invert_T(self.cameras[name].T_cam_base[k])


def _is_int(v):
    """A JSON integer (``true`` is not a scene id)."""
    return isinstance(v, int) and not isinstance(v, bool)


def _nearest_rigid(R, t):
    """A pose read from BOP's rounded matrices, canonicalised: the nearest rotation to `R` (within
    the reader's tolerance already), with `t` (m)."""
    U, _, Vt = np.linalg.svd(R)
    return make_T(U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt, t)


def _read_scene(rec_path, name, scene_id, n_steps):
    """One camera's scene through BOP's readers (:mod:`tmpl.dataset.bop`), then what a recording adds:
    every step's camera with its extrinsics, positive focal lengths."""
    from .dataset.bop import read_scene_camera, read_scene_gt

    folder = rec_path / f"{scene_id:06d}"
    sc_path = folder / "scene_camera.json"
    if not sc_path.is_file():
        raise InputError(f"{sc_path}: missing (camera {name!r} has no scene_camera.json)")
    cams = read_scene_camera(sc_path)
    K, T = {}, {}
    for k in range(n_steps):
        where = f"{sc_path}: \"{k}\""
        c = cams.get(k)
        if c is None:
            raise InputError(f"{where}: missing (recording.json has {n_steps} steps)")
        if c.T_cam_world is None:
            raise InputError(f"{where}: missing 'cam_R_w2c'/'cam_t_w2c'")
        K[k] = c.K
        T[k] = _nearest_rigid(c.T_cam_world[:3, :3], c.T_cam_world[:3, 3])
    gt_path = folder / "scene_gt.json"
    gt = {}
    if gt_path.is_file():
        gt = {k: [(g.obj_id, _nearest_rigid(g.R_cam_obj, g.t_cam_obj)) for g in items]
              for k, items in read_scene_gt(gt_path).items()}
    return RecordingCamera(name, scene_id, folder, K, T, gt)


def _check_against_workspace(rec, workspace):
    names, ws_names = set(rec.cameras), set(workspace.cameras)
    if names - ws_names:
        raise InputError(f"{rec.path}: camera(s) {', '.join(sorted(names - ws_names))} of the recording are "
                         f"not in the workspace {workspace.source} (it has {', '.join(workspace.cameras)})")
    if ws_names - names:
        raise InputError(f"{workspace.source}: camera(s) {', '.join(sorted(ws_names - names))} of the workspace "
                         f"are not in the recording {rec.path} (it has {', '.join(rec.cameras)})")
    for name in workspace.fixed:
        T_ws = workspace.cameras[name].T_base_cam
        for k, T_cam_base in rec.cameras[name].T_cam_base.items():
            D = T_cam_base @ T_ws
            dt = float(np.linalg.norm(D[:3, 3]))
            da = float(np.arccos(np.clip((np.trace(D[:3, :3]) - 1) / 2, -1, 1)))
            if dt > EXTRINSICS_TOL_M or da > EXTRINSICS_TOL_RAD:
                raise InputError(f"{rec.cameras[name].folder / 'scene_camera.json'}: fixed camera {name!r} at "
                                 f"step {k} is {dt * 1000:.1f} mm, {np.rad2deg(da):.2f} deg away from the "
                                 f"workspace's T_base_cam ({workspace.source})")


def open_recording(path, workspace=None):
    """Open and validate a recording folder.

    Parameters
    ----------
    path : path-like
    workspace : tmpl.workspace.Workspace, optional
        When given: the recording's camera names must be the workspace's, and each fixed camera's
        ``T_cam_base`` at every step must agree with the workspace's ``T_base_cam`` (within 1 mm
        and 1 mrad).

    Returns
    -------
    Recording

    Raises
    ------
    InputError
        One line naming the file and what was wrong.
    """
    path = Path(path)
    meta_path = path / "recording.json"
    if not path.is_dir():
        raise InputError(f"{path}: recording folder not found")
    if not meta_path.is_file():
        raise InputError(f"{path}: not a recording (no recording.json)")
    meta = read_json(meta_path, "recording file")
    if not isinstance(meta, dict):
        raise InputError(f"{meta_path}: expected a JSON object")
    if meta.get("format") != RECORDING_FORMAT:
        raise InputError(f"{meta_path}: unknown recording format {meta.get('format')!r} (expected {RECORDING_FORMAT})")
    cams, objs, stamps = meta.get("cameras"), meta.get("objects", {}), meta.get("stamps")
    if not isinstance(cams, dict) or not cams or not all(_is_int(v) and v >= 0 for v in cams.values()):
        raise InputError(f"{meta_path}: 'cameras' must map camera names to BOP scene ids")
    by_id = {}
    for name, sid in cams.items():
        if sid in by_id:
            raise InputError(f"{meta_path}: cameras {by_id[sid]!r} and {name!r} share BOP scene id {sid} "
                             "(one scene per camera)")
        by_id[sid] = name
    if not isinstance(objs, dict) or not all(_is_int(v) and v > 0 for v in objs.values()):
        raise InputError(f"{meta_path}: 'objects' must map object names to BOP obj_ids")
    if not isinstance(stamps, list) or not stamps or not all(isinstance(s, (int, float)) and not isinstance(s, bool)
                                                             for s in stamps):
        raise InputError(f"{meta_path}: 'stamps' must be a non-empty list of seconds")
    if np.any(np.diff(stamps) < 0) or not np.all(np.isfinite(stamps)):
        raise InputError(f"{meta_path}: 'stamps' must be finite and non-decreasing")
    cameras = {name: _read_scene(path, name, sid, len(stamps)) for name, sid in cams.items()}
    rec = Recording(path, cameras, dict(objs), stamps)
    if workspace is not None:
        _check_against_workspace(rec, workspace)
    return rec


class RecordingWriter:
    """Write a recording step by step; :meth:`close` moves it into place.

    Parameters
    ----------
    path : path-like
        The recording folder; an existing one is replaced only when the new one is complete.
    cameras : dict of str -> int
        Camera name -> BOP scene id.
    objects : dict of str -> int
        Object name -> BOP obj_id.
    image_suffix : {'.png', '.jpg'}

    Use as a context manager: on an exception the partial folder is removed.
    """

    def __init__(self, path, cameras, objects, image_suffix=".png"):
        self.path = self.check_destination(path)
        self.cameras, self.objects, self.suffix = dict(cameras), dict(objects), image_suffix
        self._created = []  # folders made above it: removed again when the recording is not written
        self.tmp = make_temporary_folder(self.path, self._created)  # swept by the next write if SIGKILLed
        self.stamps = []
        self._camera = {n: {} for n in cameras}
        self._gt = {n: {} for n in cameras}
        self._gt_info = {n: {} for n in cameras}

    @staticmethod
    def check_destination(path):
        """`path` as a Path when a recording can be written there, else InputError: it exists and is
        not a recording (replacing it would delete what it holds: only an older recording may go), or
        its folder cannot be written.  Cheap: a command calls it before any work."""
        from .outputs import check_folder

        path = Path(path)
        if path.exists() and not (path / "recording.json").is_file():
            raise InputError(f"{path}: exists and is not a recording (no recording.json); refusing to replace it")
        if path.exists() and not path.is_dir():
            raise InputError(f"{path}: exists and is not a folder; refusing to replace it")
        check_folder(f"-o {path}", path)
        return path

    def folder(self, name):
        return self.tmp / f"{self.cameras[name]:06d}"

    def add_step(self, stamp):
        """Start step ``k = len(stamps)``; returns k."""
        self.stamps.append(float(stamp))
        return len(self.stamps) - 1

    def add_image(self, name, k, rgb, K, T_cam_base, truth=(), depth_m=None, masks_visib=(), gt_info=()):
        """One camera's frame of step k.

        Parameters
        ----------
        rgb : ndarray, shape (H, W, 3), uint8, or None
            None: no image at this step (the file is left out).
        K : ndarray, shape (3, 3)
        T_cam_base : ndarray, shape (4, 4)
            Metres.
        truth : sequence of (obj_id, T_cam_obj (4, 4) metres)
        depth_m : ndarray, shape (H, W), optional
            Metres; written as BOP depth (uint16 millimetres, depth_scale 1).
        masks_visib : sequence of ndarray (H, W) bool
            One per truth entry, BOP ``mask_visib/<k>_<i>.png``.
        gt_info : sequence of dict
            BOP ``scene_gt_info`` records, one per truth entry.
        """
        import cv2

        from .dataset.bop import GtPose, SceneCamera

        folder = self.folder(name)
        T_cam_base = np.asarray(T_cam_base, float)
        self._camera[name][k] = SceneCamera(np.asarray(K, float), 1.0, T_cam_base)
        if truth:
            self._gt[name][k] = [GtPose(int(o), np.asarray(T)[:3, :3], np.asarray(T)[:3, 3]) for o, T in truth]
        if gt_info:
            self._gt_info[name][k] = list(gt_info)
        if rgb is not None:
            _imwrite(folder / "rgb" / f"{k:06d}{self.suffix}", cv2.cvtColor(np.asarray(rgb), cv2.COLOR_RGB2BGR))
        if depth_m is not None:
            d = np.clip(np.round(np.asarray(depth_m) * 1000.0), 0, 65535).astype(np.uint16)
            _imwrite(folder / "depth" / f"{k:06d}.png", d)
        for i, m in enumerate(masks_visib):
            _imwrite(folder / "mask_visib" / f"{k:06d}_{i:06d}.png", np.asarray(m, np.uint8) * 255)

    def write_file(self, relpath, text):
        """An extra file inside the recording (e.g. the workspace it used)."""
        p = self.tmp / relpath
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text)

    def close(self):
        """Write the JSON files (BOP's writers, :mod:`tmpl.dataset.bop`) and move the folder into place."""
        from .dataset.bop import write_bop_json, write_scene_camera, write_scene_gt
        from .formats import write_json

        for name in self.cameras:
            folder = self.folder(name)
            folder.mkdir(parents=True, exist_ok=True)
            write_scene_camera(self._camera[name], folder / "scene_camera.json")
            if self._gt[name]:
                write_scene_gt(self._gt[name], folder / "scene_gt.json")
            if self._gt_info[name]:
                write_bop_json(self._gt_info[name], folder / "scene_gt_info.json")
        write_json({"format": RECORDING_FORMAT, "cameras": self.cameras, "objects": self.objects,
                    "stamps": self.stamps}, self.tmp / "recording.json")
        replace_all([(self.tmp, self.path)])  # an older recording there is replaced in the same commit
        return self.path

    def abort(self):
        remove_temporary(self.tmp)
        remove_empty_folders(self._created)

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is not None:
            self.abort()
        return False


def _imwrite(path, img):
    import cv2

    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), img):
        raise InputError(f"{path}: cannot write image")
