"""A recording tracked from end to end: :func:`track_recording` (a :class:`~tmpl.pipeline.tracker.Tracker`
over its steps, the next step's images read in a thread) and ``tmpl track``
(:func:`track_command`: open and check everything, track, write, report)."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from ..errors import InputError
from .tracker import TrackParams, Tracker
from .truth import PAPER_TABLE_II, _error_summary, calibrate_noise, near_symmetries, part_symmetries, truth_poses

__all__ = ["TrackRun", "TrackResult", "set_threads", "track_recording", "tracking_detect_params", "track_command"]


@dataclass
class TrackRun:
    """A recording tracked: per step the estimates and the measurements fed, and timings.

    Attributes
    ----------
    estimates : list of StepEstimate
    steps : list of Step
    skipped : list of str
        One line per camera image that was missing or unreadable.
    seconds : dict of str -> float
        Total time per stage: 'read', 'detect', 'estimate', 'joint', 'twins'.
    regions : list of dict
        Per step, :attr:`TrackStep.regions`.
    followed : list of dict
        Per step, :attr:`TrackStep.followed`.
    searched : list of dict
        Per step, :attr:`TrackStep.searched`.
    """

    estimates: list
    steps: list
    skipped: list
    seconds: dict
    regions: list = field(default_factory=list)
    followed: list = field(default_factory=list)
    searched: list = field(default_factory=list)


def set_threads(n):
    """Run the detection kernels on `n` threads (None: leave numba's setting)."""
    if n:
        import numba

        numba.set_num_threads(min(int(n), numba.config.NUMBA_NUM_THREADS))


def track_recording(recording, tracker, progress=False, on_warning=None):
    """Run a Tracker over every step of a recording.

    The images of step k + 1 are read (and decoded) in a thread while step k is tracked: the
    decoders release the GIL, so on a machine with a core to spare reading costs no step time
    (three 640x480 JPEGs: about 10 ms of a flange step's 75).  The frames, the warnings and their
    order are those of reading each step when it comes.

    Parameters
    ----------
    recording : tmpl.recording.Recording
    tracker : Tracker
    progress : bool
        A progress bar with the current rate (steps/s).
    on_warning : callable, optional
        Called with one line per camera image missing or unreadable (that camera skips the step).

    Returns
    -------
    TrackRun
        Its 'read' seconds are the time spent waiting for each step's images.
    """
    from concurrent.futures import ThreadPoolExecutor

    hand = tracker.ws.hand
    names = list(tracker.ws.cameras)
    n = len(recording)
    run = TrackRun([], [], [], {"read": 0.0, "detect": 0.0, "estimate": 0.0, "joint": 0.0, "twins": 0.0})
    with ThreadPoolExecutor(1, thread_name_prefix="tmpl-read") as reader:
        ahead = reader.submit(_read_step, recording, names, 0) if n else None
        for k in _progress(range(n), progress):
            t0 = time.perf_counter()
            frames, cams, skipped = ahead.result()
            if k + 1 < n:
                ahead = reader.submit(_read_step, recording, names, k + 1)
            run.seconds["read"] += time.perf_counter() - t0
            for msg in skipped:
                run.skipped.append(msg)
                if on_warning:
                    on_warning(msg)
            T_base_hand = recording.T_base_hand(hand, k) if hand else None
            res = tracker.step(frames, T_base_hand, float(recording.stamps[k]), cams)
            for key, v in res.seconds.items():
                run.seconds[key] += v
            run.estimates.append(res.estimate)
            run.steps.append(res.step)
            run.regions.append(res.regions)
            run.followed.append(res.followed)
            run.searched.append(res.searched)
    return run


def _read_step(recording, names, k):
    """Step k's images and cameras of the cameras `names` (those readable), and one warning line
    per image missing or unreadable: ``(frames, cameras, lines)``."""
    from ..recording import ImageUnavailable

    frames, cams, skipped = {}, {}, []
    for name in names:
        try:
            img = recording.image(name, k)
        except ImageUnavailable as e:
            skipped.append(f"{e}; camera {name!r} skips step {k}")
            continue
        frames[name], cams[name] = img, recording.camera(name, k, img.shape)
    return frames, cams, skipped


def _progress(it, show):
    if not show:
        return it
    from tqdm import tqdm

    return tqdm(it, desc="track", unit="step")


@dataclass
class TrackResult:
    """What ``tmpl track`` did: the run, the truth (or None) and the lines to print."""

    run: TrackRun
    T_true: np.ndarray | None
    summary: str


def tracking_detect_params(base=None):
    """`base` (default :class:`tmpl.detect.DetectParams`'s defaults) with verification on the
    outline alone, as before the interior points counted (``RefineParams.min_interior_lift`` 0,
    no ``interior_retry_scale``, no ``twin_interior``): ``tmpl track``'s detector.  The cells'
    fixed lights shade the part otherwise than the renders' (which move with their camera), and
    its creases' polarity and contrast with them, crease by crease; the filters' gate stands
    guard against clutter there.  With the interior check the T-LESS cell's eye-in-hand camera
    fed 118 measurements of 200 (192 without), the bracket's main cell 132 (159), for fused
    errors about the same (0.5 mm / 0.34 deg against 0.5 / 0.25; T-LESS 1.1 / 0.52 against
    1.1 / 0.39; the flange 0.3 / 0.37 against 0.4 / 0.66)."""
    from ..detect import DetectParams

    return (DetectParams() if base is None else base).outline_only()


def track_command(recording, databases, workspace=None, output=None, measurements=None, truth=False, obj=None,
                  progress=False, on_warning=None, params=TrackParams(), plot=None, executor=None,
                  calibrate=None, detect_params=None):
    """``tmpl track``: open and check everything, track, write the estimates (and measurements).

    Parameters
    ----------
    recording : path-like
    databases : list of path-like
    workspace : path-like, optional
        Default ``RECORDING/workspace.json``.
    output, measurements, plot : path-like, optional
        Estimates JSONL; measurements JSONL (for ``tmpl fuse``); Figures 6-7.  All checked before the
        run (:class:`tmpl.outputs.OutputPlan`) and written together only when it completes.
    truth : bool
        Report Table II and the measurement errors against the recording's truth, modulo the part's
        symmetries (:func:`part_symmetries`).
    calibrate : path-like, optional
        Write the workspace with each camera's sigmas calibrated on this run's measurements over
        its last half (:func:`calibrate_noise`; needs the truth, implies `truth`).
    detect_params : tmpl.detect.DetectParams, optional
        The detector's settings (default :func:`tracking_detect_params`).
    executor : tmpl.cluster.LocalExecutor or RayExecutor, optional
        Detect each step's cameras in parallel on its workers (:class:`tmpl.cluster.DetectorPool`);
        default one after another, here.

    Returns
    -------
    TrackResult
    """
    from pathlib import Path

    from ..detect import Detector
    from ..estimation.report import format_table_ii, plot_run, table_ii
    from ..formats import estimate_record, measurement_records, write_json, write_jsonl
    from ..outputs import OutputPlan
    from ..dataset.bop import _scene_dirs
    from ..recording import open_recording
    from ..templates import check_distinct_databases
    from ..workspace import load_workspace

    recording = Path(recording)
    if not recording.is_dir():
        raise InputError(f"{recording}: recording folder not found")
    if workspace is None:
        workspace = recording / "workspace.json"
        if not workspace.is_file():
            raise InputError(f"{recording}: no workspace.json in the recording; give --workspace")
    scenes = _scene_dirs(recording)  # the recording's BOP scene folders
    plan = OutputPlan({"recording": recording / "recording.json", "workspace file": workspace,
                       "database": list(databases)},
                      {"recording's scene or models folder": scenes + [p for p in (recording / "models",) if p.is_dir()]})
    plan.add("-o", output).add("--measurements", measurements).add("--plot", plot, kind="matplotlib")
    plan.add("--calibrate", calibrate).check()
    truth = truth or calibrate is not None
    ws = load_workspace(workspace)
    rec = open_recording(recording, ws)
    set_threads(params.threads)
    check_distinct_databases(databases)
    detector = Detector(databases, tracking_detect_params() if detect_params is None else detect_params)
    check_distinct_databases(databases, [p.db for p in detector.parts])
    detector.warm_up()
    pool = None
    if executor is not None:
        from ..cluster import DetectorPool

        pool = DetectorPool(executor, detector)
    name = obj or detector.parts[0].db.name
    if rec.objects and name not in rec.objects:  # 0 measurements and exit status 0 before
        raise InputError((f"--object {name}" if obj else f"--db {databases[0]}") + f": part {name!r} is not among "
                         f"the recording's objects ({', '.join(rec.objects)})"
                         + ("" if obj else "; a database of another part?"))
    twins = near_symmetries(rec, name, params.near_symmetry_tol) if name in rec.objects else None
    tracker = Tracker(detector, ws, params, obj, twins, detect_many=pool).warm_up()
    T_true = truth_poses(rec, tracker.obj) if truth else None
    S = part_symmetries(rec, tracker.obj) if truth else None
    run = track_recording(rec, tracker, progress, on_warning)
    ws_cal = None
    if calibrate is not None:
        ws_cal, counts = calibrate_noise(run.steps, rec, tracker.obj, ws, params.estimator,
                                         slice(len(run.steps) // 2, None), S)
        if not any(counts.values()):  # the workspace would be written back unchanged, as if calibrated
            raise InputError(f"--calibrate {calibrate}: no measurement of {tracker.obj!r} in the last half of the "
                             f"run (steps {len(run.steps) // 2}-{len(run.steps) - 1}) to calibrate the sigmas on; "
                             f"nothing written")
    est_records = [estimate_record(e.k, e.stamp, e.as_dict()) for e in run.estimates]
    meas_records = measurement_records(run.steps)
    T_plot = T_true if T_true is not None else np.full((4, 4), np.nan)
    plan.write({output: output and (lambda tmp: write_jsonl(est_records, tmp)),
                measurements: measurements and (lambda tmp: write_jsonl(meas_records, tmp)),
                plot: plot and (lambda tmp: plot_run(run.estimates, T_plot, tmp)),
                calibrate: calibrate and (lambda tmp: write_json(ws_cal.to_dict(), tmp))})
    n = len(run.steps)
    per_cam = {c: sum(1 for s in run.steps for m in s.detections if m.camera == c) for c in ws.cameras}
    total = sum(run.seconds.values())
    lines = [f"tracked {tracker.obj!r} over {n} steps: measurements per camera "
             + ", ".join(f"{c} {v}" for c, v in per_cam.items())
             + f"; {sum(e.filter.n_rejected for e in (tracker.base, tracker.hand) if e)} rejected by the gate; "
             + (f"{len(tracker.twins)} near-symmetric twins tested, {tracker.n_switches} switches; " if len(tracker.twins) else "")
             + f"{n / total:.1f} steps/s (read {1000 * run.seconds['read'] / n:.1f}, detect "
             f"{1000 * run.seconds['detect'] / n:.1f}, estimate {1000 * run.seconds['estimate'] / n:.1f}, joint "
             f"{1000 * run.seconds['joint'] / n:.1f}, twins "
             f"{1000 * run.seconds['twins'] / n:.1f} ms per step)"]
    if output is not None:
        lines.append(f"wrote {output}" + (f" and {measurements}" if measurements is not None else ""))
    if plot is not None:
        lines.append(f"wrote {plot}")
    if calibrate is not None:
        lines.append(f"wrote {calibrate}: sigmas calibrated on the last half ("
                     + ", ".join(f"{c} {n} measurements" for c, n in counts.items()) + ")")
    if T_true is not None:
        sym = (f"errors modulo the part's {len(S) - 1} symmetries (models_info.json)" if len(S) > 1 else
               "the part has no symmetry in the recording's models_info.json: errors against the truth as it is")
        lines += ["", sym, "Table II, this run:", format_table_ii(table_ii(run.estimates, T_true, S)),
                  "Table II, the paper (real Baxter cell):", format_table_ii(PAPER_TABLE_II).split("\n", 1)[1],
                  "", _error_summary(run, rec, tracker.obj, T_true, S, tracker.twins)]
    return TrackResult(run, T_true, "\n".join(lines))
