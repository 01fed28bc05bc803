"""cv2.linemod trained from the very renders and masks tmpl trains from: the benchmark baseline.

The views, render windows and renderer are tmpl's own (:func:`tmpl.train.plan_views`,
:func:`tmpl.train.view_windows`, :class:`tmpl.render.Renderer`); each view's colour render (BGR, as
OpenCV expects) and mask go into ``cv2.linemod.getDefaultLINE()`` with ``addTemplate``.  Matches
become :class:`tmpl.detect.Detection` through the same NMS and coarse-pose code as tmpl's matcher,
so the two differ only in the matching itself.
"""

from __future__ import annotations

import time

import numpy as np

from .detect import Detection, nms
from .frames import make_T
from .pose import coarse_pose

__all__ = ["LinemodBaseline"]


class LinemodBaseline:
    """A cv2.linemod LINE detector (colour gradients, 2 pyramid levels, T = {5, 8}) for one or more
    parts.

    Parameters
    ----------
    parts : list of (name, Part, TrainConfig)
        The parts and the training configuration their tmpl databases were trained with.
    """

    def __init__(self, parts):
        import cv2

        self.last_match_s = (float("nan"), float("nan"))
        from .render import Renderer
        from .train import plan_views, view_windows

        self.detector = cv2.linemod.getDefaultLINE()
        self.info = {}  # (class, template id) -> (R_cam_obj, centre_obj, distance, centre offset, size, camera)
        for name, part, config in parts:
            views, centre, radius, distances = plan_views(part, config)
            windows = view_windows(config.camera, radius, distances, align=8)
            renderer = Renderer(part.mesh)
            for i in range(len(views)):
                x0, y0, w, h = windows[views.distance_index[i]]
                cam = config.camera.shifted(x0, y0, w, h)
                r = renderer.render(make_T(views.R_cam_obj[i], views.t_cam_obj[i]), cam)
                if not r.mask.any():
                    continue
                tid, bb = self.detector.addTemplate([np.ascontiguousarray(r.colour[..., ::-1])], name,
                                                    r.mask.astype(np.uint8) * 255)
                if tid < 0:
                    continue  # linemod refuses views with too few features
                offset = np.array([cam.cx - bb[0], cam.cy - bb[1]])
                self.info[(name, tid)] = (views.R_cam_obj[i], centre, views.distances[views.distance_index[i]],
                                          offset, np.array(bb[2:], float), config.camera)
            renderer.close()

    @property
    def n_templates(self):
        return len(self.info)

    def detect(self, image_rgb, camera, threshold=70.0, top_k=10, nms_iou=0.5, objects=None):
        """Match one RGB image; detections best first, after the same NMS as tmpl's.

        Parameters
        ----------
        image_rgb : ndarray, shape (H, W, 3), uint8
        camera : tmpl.camera.Camera
        objects : collection of str, optional
            Match only these parts' templates (their names), as :meth:`tmpl.detect.Detector.detect`.

        The CPU and wall seconds of cv2.linemod's ``match`` call alone (the baseline the speed
        targets compare with: the conversion to BGR, NMS and poses after it excluded) are kept in
        ``last_match_s``, ``(cpu, wall)``.
        """
        ids = [] if objects is None else sorted(objects)
        bgr = np.ascontiguousarray(image_rgb[..., ::-1])
        wall, cpu = time.perf_counter(), time.process_time()
        matches, _ = self.detector.match([bgr], float(threshold), ids)
        self.last_match_s = (time.process_time() - cpu, time.perf_counter() - wall)
        if not matches:
            return []
        boxes = np.array([[m.x, m.y, *self.info[(m.class_id, m.template_id)][4]] for m in matches], float)
        scores = np.array([m.similarity for m in matches], float)
        out = []
        for j in nms(boxes, scores, nms_iou, top_k):
            m = matches[j]
            R_t, centre, dist, offset, size, train_cam = self.info[(m.class_id, m.template_id)]
            u, v = m.x + offset[0], m.y + offset[1]
            R, t = coarse_pose(R_t, centre, dist, u, v, camera, train_cam)
            out.append(Detection(m.class_id, m.template_id, float(m.similarity), boxes[j], R, t, np.array([u, v])))
        return out
