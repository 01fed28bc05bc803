"""The stacked refinement kernel is one compiled kernel for one to eight cameras (the cameras'
gradients padded to a tuple of :data:`tmpl.refine._VIEW_SLOTS`), and the padding is never read."""

from __future__ import annotations

import numpy as np

import tmpl.refine as RF
from tmpl.camera import DEFAULT_CAMERA
from tmpl.frames import exp_so3, make_T
from tmpl.refine import CameraView, ContourModel, RefineParams, refine_pose


def _rectangle():
    """A bright 240 x 200 px rectangle of DEFAULT_CAMERA's image (identity pose, depth 0.5 m) and
    its outline as a one-view contour model (120 points, normals inward)."""
    cam, z = DEFAULT_CAMERA, 0.5
    t = np.linspace(0.0, 1.0, 30, endpoint=False)
    sides = [(200 + 240 * t, np.full(30, 140.0), 0.0, 1.0), (200 + 240 * t, np.full(30, 340.0), 0.0, -1.0),
             (np.full(30, 200.0), 140 + 200 * t, 1.0, 0.0), (np.full(30, 440.0), 140 + 200 * t, -1.0, 0.0)]
    P = np.concatenate([np.stack([(u - cam.cx) / cam.fx * z, (v - cam.cy) / cam.fy * z, np.full(30, z)], 1)
                        for u, v, _, _ in sides])
    Q = np.concatenate([np.tile([nx, ny, 0.0], (30, 1)) for _, _, nx, ny in sides])
    model = ContourModel([P], [Q], np.eye(3)[None], np.zeros((1, 3)), np.array([0.0, 0.0, z]))
    img = np.full((cam.height, cam.width), 60, np.uint8)
    img[140:340, 200:440] = 190
    return model, img


def _views(img, n):
    """`n` cameras seeing `img`, each from the base frame turned by a small angle of its own (their
    ``T_cam_base``), so that the stacked residuals differ per camera."""
    views = []
    for i in range(n):
        T_cam_base = make_T(exp_so3([0.0, 0.0, 0.004 * i]), [0.0005 * i, 0.0, 0.0])
        views.append(CameraView.from_image(img, DEFAULT_CAMERA, T_cam_base))
    return views


def _start():
    return make_T(exp_so3([0.01, -0.015, 0.02]), [0.003, -0.002, 0.004])


_KERNEL = RF._refine_level_kernel


def _slot_counts():
    """The lengths of the gradient tuples (gxs: the kernel's 11th argument) of every compiled or
    loaded kernel of this process."""
    return {len(sig[10]) for sig in _KERNEL.signatures}


def test_one_kernel_for_one_to_eight_cameras(monkeypatch):
    """refine_pose with 1, 2, 3, 5 and 8 cameras hands the kernel tuples of 8 gradients (one
    kernel type; one per number of cameras before, each compiled on a cold cache at its first
    use), with 9 cameras the next multiple, 16; no other tuple length is ever compiled."""
    model, img = _rectangle()
    views = _views(img, 9)
    kernel, lengths = RF._refine_level_kernel, []

    def recording(*args):
        lengths.append((len(args[10]), len(args[11]), len(args[8])))  # gxs, gys, T_cb
        return kernel(*args)

    monkeypatch.setattr(RF, "_refine_level_kernel", recording)
    for n in (1, 2, 3, 5, 8, 9):
        lengths.clear()
        res = refine_pose(model, views[:n], _start())
        assert res.n_inliers >= 100 * n  # the kernel ran on every camera's points
        slots = RF._VIEW_SLOTS * (1 if n <= RF._VIEW_SLOTS else 2)
        assert lengths and all(x == (slots, slots, n) for x in lengths)
    assert _slot_counts() and all(k % RF._VIEW_SLOTS == 0 for k in _slot_counts())


def test_padding_is_never_read(monkeypatch):
    """The placeholders past the cameras do not change a refinement: padded with 1x1 zeros or with
    large random gradients, the same pose to the bit, the same iterations and inliers."""
    model, img = _rectangle()
    views = _views(img, 3)
    params = RefineParams(levels=(1, 0))
    ref = [refine_pose(model, views[:n], _start(), params) for n in (1, 2, 3)]
    rng = np.random.default_rng(0)

    def noisy(arrays):
        junk = [rng.normal(0, 500, (480, 640)).astype(arrays[0].dtype) for _ in range(RF._VIEW_SLOTS - len(arrays))]
        return tuple(arrays) + tuple(junk)

    monkeypatch.setattr(RF, "_slots", noisy)
    for r, n in zip(ref, (1, 2, 3)):
        again = refine_pose(model, views[:n], _start(), params)
        assert again.T_base_obj.tobytes() == r.T_base_obj.tobytes()
        assert (again.iterations, again.n_inliers, again.converged) == (r.iterations, r.n_inliers, r.converged)
    assert not np.allclose(ref[0].T_base_obj, _start())  # it moved: the test refines something


def test_tracker_warm_up_loads_the_kernel_of_the_largest_stack(trained, monkeypatch):
    """Tracker.warm_up refines on as many stacked views as the tracker can stack, one call per
    kernel: a workspace of two fixed cameras and a hand camera at most 8 (the per-camera weighed
    joint stack repeats each fixed camera up to 4 times), three fixed cameras 12 (the 16-slot
    kernel too), or 4 with the weighing off."""
    from tmpl.detect import Detector
    from tmpl.pipeline import TrackParams, Tracker
    from tmpl.sim.cell import camera_looking_at, default_workspace, isotropic_workspace

    stacks = []

    def counting(model, views, T, params=RF.RefineParams()):
        stacks.append(len(views))
        return refine_pose(model, views, T, params)

    monkeypatch.setattr(RF, "refine_pose", counting)
    detector = Detector([trained.db])
    target = np.array([0.6, 0.0, 0.0])
    fixed = {n: camera_looking_at(target + off, target) for n, off in
             (("a", [-0.9, 0.0, 0.8]), ("b", [0.1, 1.0, 0.65]), ("c", [0.1, -1.0, 0.65]))}
    three = isotropic_workspace({"hand": None, **fixed}, 0.01, 0.01, 0.001, 0.001)
    for ws, params, expected in ((default_workspace(), TrackParams(), [8]), (three, TrackParams(), [8, 12]),
                                 (three, TrackParams(joint_per_camera=False), [4])):
        stacks.clear()
        Tracker(detector, ws, params).warm_up()
        assert stacks == expected
    assert {RF._VIEW_SLOTS, 2 * RF._VIEW_SLOTS} <= _slot_counts()
