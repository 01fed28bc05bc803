"""Offline training: viewing sphere -> renders -> LINE-2D features -> template database.

Each view is rendered in a window of the training image just large enough for the part's bounding
sphere at that distance (the same intrinsics, principal point shifted), so rendering costs what the
part covers rather than the whole image; the window origin is aligned to the coarsest pyramid level
so every level's coordinates agree with the full training image.
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import interrupt
from .cad import load_part, text_name
from .cluster import default_workers
from .camera import DEFAULT_CAMERA, Camera
from .errors import InputError, input_file
from .features import ContourParams, FeatureParams
from .frames import make_T
from .outputs import OutputPlan
from .templates import TemplateDB, save_db
from .viewsphere import angular_spacing, default_distances, icosphere_viewpoints, inplane_angles, sample_views

__all__ = ["TrainConfig", "TrainResult", "train", "plan_views", "view_windows", "render_and_extract",
           "default_workers", "train_catalogue", "PartOutcome", "up_to_date", "catalogue_outputs"]

_MARGIN_PX = 10
_MIN_SPAN_PX = 16  # a part spanning fewer pixels than this at a distance yields no template
_MAX_DISTANCE_M = 50.0  # the renderer's far plane is at 100 m
_MIN_CLEARANCE_M = 0.01  # the renderer's near plane: the camera keeps this far from the part
_MAX_WINDOW_PX = 4096  # largest render window (offscreen framebuffers are limited)
_MAX_VIEWS = 1_000_000


@dataclass(frozen=True)
class TrainConfig:
    """Every training parameter, with its default.

    Attributes
    ----------
    level : int
        Icosphere subdivision level (2: 162 viewpoints on the sphere, ~15 degrees apart).
    sphere : {'upper', 'full'}
        Viewpoints over the upper hemisphere (z >= 0 in the object frame) or the whole sphere.
    distances : tuple of float or None
        Camera-to-part-centre distances (m); None picks three so that the part spans about 50%, 35%
        and 25% of the shorter image side.
    inplane_step_deg, inplane_range_deg : float
        In-plane rotations ``-range, -range + step, ..., +range`` (degrees); range >= 180 covers the
        full circle.
    units : {'mm', 'cm', 'm'}
        Units of the CAD file.
    camera : Camera
        Training intrinsics and image size.
    features : FeatureParams
    contour : ContourParams
        The contour model of each view (for pose refinement and verification).
    min_features : int
        Views with fewer features than this at level 0, or than ``min_features >> l`` at level l,
        are left out (too little edge structure to match reliably).
    """

    level: int = 2
    sphere: str = "upper"
    distances: tuple | None = None
    inplane_step_deg: float = 15.0
    inplane_range_deg: float = 30.0
    units: str = "mm"
    camera: Camera = DEFAULT_CAMERA
    features: FeatureParams = field(default_factory=FeatureParams)
    contour: ContourParams = field(default_factory=ContourParams)
    min_features: int = 16

    def __post_init__(self):
        """The library's boundary: the CLI's ranges (a level of -1, a NaN or text distance, an
        in-plane step of 0, a camera dict were accepted and failed, or hung, inside the planning)."""
        from .checks import integer, number

        integer(self.level, "TrainConfig.level", 0, 5)
        if self.sphere not in ("upper", "full"):
            raise InputError(f"TrainConfig.sphere: expected 'upper' or 'full', got {self.sphere!r}")
        if self.distances is not None:
            if isinstance(self.distances, (str, bytes)) or not hasattr(self.distances, "__len__") or not self.distances:
                raise InputError(f"TrainConfig.distances: expected a tuple of distances (m), got {self.distances!r}")
            object.__setattr__(self, "distances", tuple(number(d, "TrainConfig.distances (m)", 0.0, 1e3, lo_open=True)
                                                        for d in self.distances))
        number(self.inplane_step_deg, "TrainConfig.inplane_step_deg", 0.0, 360.0, lo_open=True)
        number(self.inplane_range_deg, "TrainConfig.inplane_range_deg", 0.0, 360.0)
        if self.units not in ("mm", "cm", "m"):
            raise InputError(f"TrainConfig.units: expected 'mm', 'cm' or 'm', got {self.units!r}")
        for name, cls in (("camera", Camera), ("features", FeatureParams), ("contour", ContourParams)):
            if not isinstance(getattr(self, name), cls):
                raise InputError(f"TrainConfig.{name}: expected a {cls.__name__}, got {type(getattr(self, name)).__name__}")
        integer(self.min_features, "TrainConfig.min_features", 1, 1 << 15)

    def sampling_dict(self, distances):
        return {"level": self.level, "sphere": self.sphere, "distances_m": list(map(float, distances)),
                "inplane_step_deg": self.inplane_step_deg, "inplane_range_deg": self.inplane_range_deg,
                "min_features": self.min_features}


@dataclass
class TrainResult:
    """What `train` made: the database, where it went, and figures about the run."""

    db: TemplateDB
    path: Path | None
    n_views: int
    n_dropped: int
    spacing_deg: float
    seconds: float

    @property
    def templates_per_s(self):
        return len(self.db) / self.seconds if self.seconds > 0 else float("inf")


def _bounding_sphere(mesh):
    centre = np.asarray(mesh.bounding_box.centroid, dtype=float)
    radius = float(np.linalg.norm(np.asarray(mesh.vertices) - centre, axis=1).max())
    return centre, radius


def plan_views(part, config):
    """The views to render for `part`: (ViewSet, centre (3,), radius (m), distances)."""
    centre, radius = _bounding_sphere(part.mesh)
    distances = config.distances or default_distances(radius, config.camera)
    distances = [float(d) for d in distances]
    which = "--distances" if config.distances else "default distances (from the part and the camera; set --distances)"
    close = [d for d in distances if d <= radius * 1.05 or d - radius < _MIN_CLEARANCE_M]
    if close:
        raise InputError(f"{which}: {close[0]:g} m puts the camera inside the part or closer than "
                         f"{_MIN_CLEARANCE_M * 100:g} cm to it (its bounding sphere has radius {radius:.3g} m)")
    f = 0.5 * (config.camera.fx + config.camera.fy)
    far = [d for d in distances if f * 2 * radius / d < _MIN_SPAN_PX or d > _MAX_DISTANCE_M]
    if far:
        raise InputError(f"{which}: at {far[0]:g} m the part spans {f * 2 * radius / far[0]:.1f} pixels "
                         f"(at most {_MAX_DISTANCE_M:g} m, and at least {_MIN_SPAN_PX} pixels across)")
    try:
        n = (len(icosphere_viewpoints(config.level, config.sphere)) * len(distances)
             * len(inplane_angles(config.inplane_step_deg, config.inplane_range_deg)))
        if n > _MAX_VIEWS:
            raise InputError(f"--inplane-step/--level: {n} views to render, more than {_MAX_VIEWS}")
        views = sample_views(config.level, distances, config.inplane_step_deg, config.inplane_range_deg,
                             config.sphere, centre)
    except ValueError as e:
        raise InputError(str(e)) from None
    return views, centre, radius, distances


def view_windows(camera, radius, distances, align):
    """Per distance, the window ``(x0, y0, w, h)`` of the training image that holds the part.

    The window covers the bounding sphere's projection (a part on the optical axis) plus a margin,
    and its origin and size are multiples of `align` pixels.
    """
    out = []
    for d in distances:
        r_px = max(camera.fx, camera.fy) * radius / math.sqrt(d * d - radius * radius) + _MARGIN_PX
        x0 = int(math.floor((camera.cx - r_px) / align) * align)
        y0 = int(math.floor((camera.cy - r_px) / align) * align)
        x1 = int(math.ceil((camera.cx + r_px + 1) / align) * align)
        y1 = int(math.ceil((camera.cy + r_px + 1) / align) * align)
        out.append((x0, y0, x1 - x0, y1 - y0))
    return out


def render_and_extract(renderer, T_cam_obj, camera, window, params, contour=ContourParams()):
    """Render one view in its window; extract its features at every pyramid level and its contour.

    Returns
    -------
    bbox : ndarray, shape (4,), int32
        ``[x, y, w, h]`` of the part's mask in training-image pixels (all zeros if not visible).
    feats : list of ndarray
        Per level, ``(n, 3)`` int16 (x, y, bin) relative to ``bbox[:2] >> level``.
    model : (ndarray, ndarray, ndarray)
        The view's contour points and edge normals, ``(P, 3)`` float32 each, object frame, and
        their polarity flags ``(P,)`` bool (:func:`tmpl.features.extract_contour`).
    """
    import cv2

    from .features import extract_contour, extract_features

    x0, y0, w, h = window
    win_cam = camera.shifted(x0, y0, w, h)
    r = renderer.render(T_cam_obj, win_cam)
    mask = r.mask
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        empty = np.zeros((0, 3), np.float32)
        return (np.zeros(4, np.int32), [np.zeros((0, 3), np.int16)] * params.pyramid_levels,
                (empty, empty, np.zeros(0, bool)))
    bbox = np.array([x0 + xs.min(), y0 + ys.min(), xs.max() - xs.min() + 1, ys.max() - ys.min() + 1], np.int32)
    # Features only need the part's box plus the filters' reach; keep the crop on the pyramid grid.
    a = 2 ** params.pyramid_levels
    pad = params.blur_ksize + 4
    cx0 = max(0, (xs.min() - pad) // a * a)
    cy0 = max(0, (ys.min() - pad) // a * a)
    cx1, cy1 = min(w, xs.max() + pad + 1), min(h, ys.max() + pad + 1)
    img = r.colour[cy0:cy1, cx0:cx1]
    m = mask[cy0:cy1, cx0:cx1].astype(np.uint8) * 255
    ox, oy = x0 + cx0, y0 + cy0
    feats = []
    for level in range(params.pyramid_levels):
        if level:
            img = cv2.pyrDown(img)
            m = cv2.pyrDown(m)
        f = extract_features(img, m > 127, params, params.num_features >> level).astype(np.int32)
        f[:, 0] += (ox >> level) - (int(bbox[0]) >> level)
        f[:, 1] += (oy >> level) - (int(bbox[1]) >> level)
        feats.append(f.astype(np.int16))
    return bbox, feats, extract_contour(r.colour, r.depth, win_cam, T_cam_obj, contour)


# --- worker process state -------------------------------------------------------------------------
class _WorkerState:
    """What a training worker holds for one part: its renderer and the extraction parameters."""

    def __init__(self, mesh, camera, params, contour):
        from .cluster import single_threaded
        from .render import Renderer

        single_threaded()  # parallelism comes from the worker processes, not threads within them
        self.renderer = Renderer(mesh)
        self.camera, self.params, self.contour = camera, params, contour

    def close(self):
        self.renderer.close()


def _setup_worker(context):
    """A worker's state for one part: ``context = (mesh, camera, feature params, contour params)``."""
    return _WorkerState(*context)


def _work(state, chunk):
    return [render_and_extract(state.renderer, T, state.camera, window, state.params, state.contour)
            for T, window in chunk]


def _render_only(state, chunk):
    for T, window in chunk:
        state.renderer.render(T, state.camera.shifted(*window))
    return len(chunk)


def _part_task(fn, part, config):
    """The executor's task for one part: every worker renders its mesh (sent once per worker)."""
    from .cluster import Task

    return Task(_setup_worker, fn, (part.mesh, config.camera, config.features, config.contour))


def _run_pool(fn, part, config, chunks, workers, on_result):
    from .cluster import LocalExecutor

    with LocalExecutor(workers) as ex:
        ex.map(_part_task(fn, part, config), chunks, on_result)


def _prepare(model_path, config):
    part = load_part(model_path, config.units)
    views, centre, radius, distances = plan_views(part, config)
    windows = view_windows(config.camera, radius, distances, align=2 ** (config.features.pyramid_levels + 1))
    big = [(d, w) for d, w in zip(distances, windows) if max(w[2], w[3]) > _MAX_WINDOW_PX]
    if big:
        raise InputError(f"--distances/--camera: at {big[0][0]:g} m the part needs a {big[0][1][2]}x{big[0][1][3]} "
                         f"pixel render, more than {_MAX_WINDOW_PX} (train farther away or with a smaller camera)")
    return part, views, centre, distances, _chunks(views, windows, size=8)


def render_rate(model_path, config=TrainConfig(), workers=None):
    """Benchmark baseline: render the very views `train` renders, and nothing else.

    Returns
    -------
    n_views : int
    seconds : float
        Wall time of the rendering, worker start-up included (as in `train`).
    """
    part, views, _, _, chunks = _prepare(model_path, config)
    workers = default_workers() if workers is None else _workers(workers)
    t0 = time.perf_counter()
    _run_pool(_render_only, part, config, chunks, workers, lambda n: None)
    return len(views), time.perf_counter() - t0


def _workers(workers):
    """`workers` given to the library: a positive integer (0, -1 and 1.5 were taken as 1)."""
    from .checks import integer

    if not isinstance(workers, (int, np.integer)) or isinstance(workers, bool):
        raise InputError(f"workers: expected a positive integer, got {workers!r}")
    return integer(workers, "workers", 1, 4096)


def _chunks(views, windows, size):
    items = [(make_T(views.R_cam_obj[i], views.t_cam_obj[i]), windows[views.distance_index[i]])
             for i in range(len(views))]
    return [items[i:i + size] for i in range(0, len(items), size)]


def train(model_path, config=TrainConfig(), output=None, workers=None, progress=False, log=None, inputs=None):
    """Train the template database of one part.

    Parameters
    ----------
    model_path : str or path-like
        STL, PLY or OBJ file in ``config.units``.
    config : TrainConfig
    output : str or path-like, optional
        Where to write the HDF5 database (atomically).  None keeps it in memory only.
    workers : int, optional
        Processes rendering and extracting in parallel (default: the machine's cores).  The result
        is the same for any number of workers.  Workers are spawned (a fresh interpreter each, so
        no OpenGL state is shared): a script calling `train` with several workers needs the usual
        ``if __name__ == "__main__":`` guard.  They die with this process, even when it is killed
        with SIGKILL (Linux), leave Ctrl-C to it, and are killed when an exception (an interrupt)
        ends the run.
    progress : bool
        Show a tqdm progress bar over views (on stderr).
    log : callable, optional
        Called with one-line messages about the plan (views, spacing).
    inputs : dict of str -> path-like, optional
        Other input files by label (a camera file): `output` must not be one of them, nor the model.

    Returns
    -------
    TrainResult

    Raises
    ------
    InputError
        Bad model file, bad parameters, or an unwritable output.
    """
    from tqdm import tqdm

    log = log or (lambda msg: None)
    if not isinstance(config, TrainConfig):
        raise InputError(f"train: config: expected a TrainConfig, got {type(config).__name__}")
    if not isinstance(model_path, (str, os.PathLike)) or not str(model_path):
        raise InputError(f"train: model_path: expected the path of a CAD file, got {model_path!r}")
    if output is not None:
        OutputPlan({"model": model_path, **(inputs or {})}).add("-o", output).check()
    part, views, centre, distances, chunks = _prepare(model_path, config)
    interrupt.check()  # a Ctrl-C swallowed by a dependency's import-time `except BaseException`
    spacing = float(np.degrees(np.median(angular_spacing(views.viewpoints))))
    log(f"{part.name}: {len(part.mesh.faces)} faces, diameter {part.diameter * 1000:.1f} mm; "
        f"{len(views.viewpoints)} viewpoints ({spacing:.1f} deg apart) x {len(distances)} distances "
        f"({', '.join(f'{d:.3f}' for d in distances)} m) x {len(views.inplane)} in-plane rotations "
        f"= {len(views)} views")
    workers = default_workers() if workers is None else _workers(workers)
    t0 = time.perf_counter()
    results = []
    bar = tqdm(total=len(views), unit="view", disable=not progress, leave=False)

    def collect(out):
        interrupt.check()
        results.extend(out)
        bar.update(len(out))

    try:
        _run_pool(_work, part, config, chunks, workers, collect)
    finally:
        bar.close()
    db, dropped = _assemble(part, config, views, distances, centre, results)
    path = save_db(db, output) if output is not None else None
    db.path = path
    seconds = time.perf_counter() - t0
    return TrainResult(db=db, path=path, n_views=len(views), n_dropped=dropped, spacing_deg=spacing,
                       seconds=seconds)


def _assemble(part, config, views, distances, centre, results):
    params = config.features
    keep = [i for i, (bbox, feats, _) in enumerate(results)
            if bbox[2] > 0 and all(len(f) >= config.min_features >> lvl for lvl, f in enumerate(feats))]
    if not keep:
        raise InputError(f"{part.path}: no view of the part has {config.min_features} or more strong "
                         f"gradient features; is the part visible at these distances?")
    keep = np.array(keep)
    cam = config.camera
    meta = {
        "model_file": text_name(part.path.name), "model_sha256": part.sha256, "model_units": part.units,
        "diameter_m": part.diameter, "sampling": config.sampling_dict(distances),
        "features": params.to_dict(), "contour": config.contour.to_dict(),
    }
    db = TemplateDB(
        name=part.name, camera=cam, R_cam_obj=views.R_cam_obj[keep], t_cam_obj=views.t_cam_obj[keep],
        bbox=np.stack([results[i][0] for i in keep]),
        centre_px=np.tile([cam.cx, cam.cy], (len(keep), 1)),
        viewpoint_index=views.viewpoint_index[keep], distance_index=views.distance_index[keep],
        inplane_index=views.inplane_index[keep], distance_m=views.distances[views.distance_index[keep]],
        features=[[results[i][1][level] for i in keep] for level in range(params.pyramid_levels)],
        model_vertices=part.vertex_subsample(), model_centre=centre, model_surface=part.surface_samples(),
        meta=meta, contour_points=[results[i][2][0] for i in keep],
        contour_normals=[results[i][2][1] for i in keep], contour_polar=[results[i][2][2] for i in keep])
    return db, len(views) - len(keep)


# --- a catalogue of parts -------------------------------------------------------------------------
@dataclass
class PartOutcome:
    """What became of one part of a catalogue.

    Attributes
    ----------
    model, path : Path
        The CAD file and its database.
    status : {'written', 'up to date', 'failed'}
        'up to date': the database was there with the same model sha256 and parameters (skipped).
    n_templates, n_dropped : int
    seconds : float
        From the part's planning to its database written.
    error : str or None
        The one-line reason of a failure.
    """

    model: Path
    path: Path
    status: str
    n_templates: int = 0
    n_dropped: int = 0
    seconds: float = 0.0
    error: str | None = None

    @property
    def ok(self):
        return self.status != "failed"

    def line(self):
        """The part's one line (a failure's is its error)."""
        if self.status == "failed":
            return self.error
        if self.status == "up to date":
            return f"skipped {self.path}: up to date ({self.n_templates} templates, same model sha256 and parameters)"
        dropped = f" ({self.n_dropped} views with too few features left out)" if self.n_dropped else ""
        rate = self.n_templates / self.seconds if self.seconds > 0 else float("inf")
        return f"wrote {self.path}: {self.n_templates} templates{dropped} in {self.seconds:.1f} s ({rate:.1f} templates/s)"


def expected_meta(part, config, distances):
    """The provenance a database of `part` trained with `config` carries (JSON values, as stored)."""
    import json

    meta = {"model_sha256": part.sha256, "model_units": part.units, "sampling": config.sampling_dict(distances),
            "features": config.features.to_dict(), "contour": config.contour.to_dict(),
            "camera": config.camera.to_dict()}
    return json.loads(json.dumps(meta))


def up_to_date(path, part, config, distances):
    """The database at `path` if it holds `part` trained with `config` (same model sha256 and
    parameters, the current format), else None (absent, damaged, or other parameters)."""
    import json

    from .templates import FORMAT_VERSION, load_db

    if not Path(path).is_file():
        return None
    try:
        db = load_db(path)
    except InputError:
        return None
    have = {k: db.meta.get(k) for k in ("model_sha256", "model_units", "sampling", "features", "contour")}
    have["camera"] = db.camera.to_dict()
    same = json.dumps(json.loads(json.dumps(have)), sort_keys=True) == json.dumps(
        expected_meta(part, config, distances), sort_keys=True)
    return db if same and db.meta.get("format") == FORMAT_VERSION else None


def catalogue_outputs(models, out_dir):
    """``out_dir/<stem>.h5`` per model; InputError when two parts would write the same database."""
    outputs, seen = [], {}
    for m in models:
        p = Path(out_dir) / f"{Path(m).stem}.h5"
        if p in seen:
            raise InputError(f"{m}: its database {p} is also {seen[p]}'s (parts need distinct file names)")
        seen[p] = m
        outputs.append(p)
    return outputs


def _check_model_file(path):
    """InputError unless `path` names a readable model file of a supported format (not its content)."""
    from .cad import SUPPORTED_SUFFIXES

    if path.suffix.lower() not in SUPPORTED_SUFFIXES:
        raise InputError(f"{path}: unsupported model format {path.suffix!r} (expected STL, PLY or OBJ)")
    input_file(path, "model file")


def train_catalogue(models, config=TrainConfig(), outputs=None, executor=None, progress=False, on_part=None,
                    inputs=None, out_dir="templates"):
    """Train a catalogue of parts, each part's views split into chunks across the executor's workers.

    The driver (this process) plans each part (mesh, views), sends its mesh to the workers once, and
    assembles and writes each database atomically as its chunks come back, while the workers go on
    with the next part (with Ray).  A part whose database is there already with the same model
    sha256 and parameters is skipped (a run interrupted half-way resumes where it stopped); a part
    that fails (a bad mesh, an unwritable output) is reported and the others are trained.  A model
    file that is missing, unreadable or of an unknown format is refused before anything is trained
    (InputError), since rerunning the corrected list skips the parts already trained.  The
    databases equal those `train` makes, template for template, for any executor.

    Parameters
    ----------
    models : list of path-like
        CAD files (``config.units``).
    config : TrainConfig
    outputs : list of path-like, optional
        One database per model (default ``out_dir/<stem>.h5``).
    executor : LocalExecutor or RayExecutor, optional
        Default: local workers on every core.  Not closed here.
    progress : bool
        One tqdm bar over the catalogue's views (stderr); its total grows as parts are planned.
    on_part : callable, optional
        Called with each :class:`PartOutcome` as the part finishes (in catalogue order).
    inputs : dict of str -> path-like, optional
        Other input files (a camera file): no output may be one of them.

    Returns
    -------
    list of PartOutcome
        In catalogue order.
    """
    from tqdm import tqdm

    from .cluster import LocalExecutor
    from .outputs import OutputPlan

    models = [Path(m) for m in models]
    for m in models:  # a typo in the list is refused before hours of training, not found at its turn
        _check_model_file(m)
    outputs = [Path(p) for p in outputs] if outputs is not None else catalogue_outputs(models, out_dir)
    if len(outputs) != len(models):
        raise ValueError(f"outputs: expected {len(models)}, got {len(outputs)}")
    on_part = on_part or (lambda o: None)
    own = executor is None
    executor = executor or LocalExecutor()
    bar = tqdm(total=0, unit="view", disable=not progress, leave=False)
    outcomes = []

    def batches():
        for model, out in zip(models, outputs):
            t0 = time.perf_counter()
            try:
                OutputPlan({"model": models, **(inputs or {})}).add("-o", out).check()
                part, views, centre, distances, chunks = _prepare(model, config)
            except InputError as e:
                yield (model, out, t0, None), None, e
                continue
            interrupt.check()
            db = up_to_date(out, part, config, distances)
            if db is not None:
                yield (model, out, t0, len(db)), None, None
                continue
            bar.total += len(views)
            bar.refresh()
            yield (model, out, t0, (part, views, centre, distances)), _part_task(_work, part, config), chunks

    def collect(out):
        interrupt.check()
        bar.update(len(out))

    try:
        for (model, out, t0, plan), res in executor.map_many(batches(), collect):
            outcome = _finish_part(model, out, t0, plan, res, config)
            outcomes.append(outcome)
            bar.clear()
            on_part(outcome)
            bar.refresh()
    finally:
        bar.close()
        if own:
            executor.close()
    return outcomes


def _finish_part(model, out, t0, plan, res, config):
    """A part's outcome: its database assembled and written, skipped, or its failure."""
    from .templates import save_db

    if isinstance(plan, int):
        return PartOutcome(model, out, "up to date", n_templates=plan)
    if isinstance(res, Exception):
        msg = str(res) if isinstance(res, InputError) else f"{model}: training failed ({type(res).__name__}: {res})"
        return PartOutcome(model, out, "failed", error=" ".join(msg.split()))
    part, views, centre, distances = plan
    results = [r for chunk in res for r in chunk]
    try:
        db, dropped = _assemble(part, config, views, distances, centre, results)
        save_db(db, out)
    except InputError as e:
        return PartOutcome(model, out, "failed", error=str(e))
    return PartOutcome(model, out, "written", n_templates=len(db), n_dropped=dropped,
                       seconds=time.perf_counter() - t0)
