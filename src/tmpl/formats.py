"""Readers and writers of the files other tools rely on (../shared/CONVENTIONS.md).

Detection JSON (format 1) here; the measurement and estimate JSONL of the estimation stage beside it.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

import numpy as np

__all__ = ["DETECTION_FORMAT", "detections_record", "write_json_atomic"]

DETECTION_FORMAT = 1


def detections_record(image_name, image_shape, camera, detections, time_ms):
    """The detection JSON object for one image.

    Parameters
    ----------
    image_name : str
    image_shape : tuple
        ``(H, W[, C])``.
    camera : tmpl.camera.Camera
        The camera the poses are expressed in.
    detections : list of tmpl.detect.Detection
    time_ms : float
    """
    return {"format": DETECTION_FORMAT, "image": str(image_name), "width": int(image_shape[1]),
            "height": int(image_shape[0]), "K": np.asarray(camera.K).tolist(), "time_ms": round(float(time_ms), 2),
            "detections": [d.to_dict() for d in detections]}


def write_json_atomic(obj, path):
    """Write JSON to `path` through a temporary file in the same folder and a rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".tmp-", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(obj, f, indent=1)
            f.write("\n")
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path
