"""The joint measurement's per-camera weights drawn from each camera's scatter pooled over its
recent joint refinements (``TrackParams.joint_weight_steps``, :class:`tmpl.pipeline.joint.ScatterPool`)."""

import numpy as np
import pytest

from tmpl.errors import InputError
from tmpl.pipeline.joint import ScatterPool
from tmpl.pipeline.tracker import TrackParams

from test_track import recording, small_db  # noqa: F401  (the six-step rendered cell and its database)


def test_pool_median_keeps_one_wild_scatter_from_flipping_the_weights():
    pool = ScatterPool(5)
    f = pool.for_cameras(["left", "torso"])
    for _ in range(4):
        np.testing.assert_allclose(f(np.array([1e-5, 1.2e-5])), [1e-5, 1.2e-5])
    # one step where the torso camera's samplings happen to scatter 7 times more: its weight holds
    np.testing.assert_allclose(f(np.array([1e-5, 7e-5])), [1e-5, 1.2e-5])
    # this step's alone (1): the wild one passes through
    np.testing.assert_allclose(ScatterPool(1).for_cameras(["left", "torso"])(np.array([1e-5, 7e-5])), [1e-5, 7e-5])
    # the history is per camera, whatever the order of the views, and at most `steps` long
    g = pool.for_cameras(["torso"])
    for _ in range(5):
        g(np.array([3e-5]))
    assert pool.history["torso"] == [3e-5] * 5 and len(pool.history["left"]) == 5
    pool.clear()
    assert pool.history == {}
    with pytest.raises(ValueError, match="2 scatters for 1 cameras"):
        g(np.array([1e-5, 1e-5]))


@pytest.mark.parametrize("bad", [0, -1, 2.5, None])
def test_pool_steps_refused(bad):
    with pytest.raises(InputError, match="joint_weight_steps"):
        ScatterPool(bad)
    with pytest.raises(InputError, match="joint_weight_steps"):
        TrackParams(joint_weight_steps=bad)


def test_tracker_pools_each_fixed_cameras_scatter_and_forgets_it_on_a_restart(recording, small_db, monkeypatch):
    """Through the Tracker: with ``joint_weight_steps`` each joint refinement gets the pool of the
    cameras it covers, which then holds one scatter per joint refinement and camera (at most the
    steps asked); a restart of estimator I clears it; with 1 no pool is passed (as before)."""
    from tmpl.detect import Detector
    from tmpl.pipeline import Tracker, track_recording
    from tmpl.pipeline import tracker as trk
    from tmpl.recording import open_recording
    from tmpl.workspace import load_workspace

    ws = load_workspace(recording / "workspace.json")
    rec = open_recording(recording, ws)
    det = Detector([small_db])
    calls = []
    real = trk.joint_refine

    def spy(*args):
        calls.append(args[-1])
        return real(*args)

    monkeypatch.setattr(trk, "joint_refine", spy)
    tracker = Tracker(det, ws, TrackParams(joint_weight_steps=3))
    run = track_recording(rec, tracker)
    n = sum(s.joint is not None for s in run.steps)
    assert n >= 3 and len(calls) >= n and all(c is not None for c in calls)
    hist = tracker._scatter.history
    assert set(hist) == {"left", "torso"} and all(1 <= len(h) <= 3 for h in hist.values())
    assert len(hist["left"]) == min(3, len(calls))
    # estimator I restarts: the next joint refinement starts a new history
    tracker.base.filter.reset(tracker.base.filter.estimate())
    s = run.steps[-1]
    tracker._joint([m for m in s.detections if m.camera != "hand"],
                   {n: (rec.image(n, 5), rec.camera(n, 5, rec.image(n, 5).shape), {}) for n in ("left", "torso")})
    assert all(len(h) == 1 for h in tracker._scatter.history.values()) and tracker._scatter.history

    calls.clear()
    track_recording(rec, Tracker(det, ws, TrackParams(joint_weight_steps=1)))
    assert calls and all(c is None for c in calls)
