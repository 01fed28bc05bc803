"""The ``tmpl`` command: thin typer commands over the library.

Each command parses its options, calls one library function and prints.  Bad input raises
:class:`tmpl.errors.InputError` in the library; here it becomes one line on stderr and exit status 2.
"""

from __future__ import annotations

import sys
import warnings
from enum import Enum
from pathlib import Path
from typing import List, Optional

import typer

from .errors import InputError

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="Find untextured parts from their CAD models and estimate their pose with several cameras.")


class Units(str, Enum):
    mm = "mm"
    cm = "cm"
    m = "m"


class Sphere(str, Enum):
    upper = "upper"
    full = "full"


def _fail(msg):
    typer.echo(f"tmpl: error: {msg}", err=True)
    raise typer.Exit(2)


def _warn_line(message, category, filename, lineno, file=None, line=None):
    print(f"tmpl: warning: {message}", file=sys.stderr)


@app.command()
def train(
    model: Path = typer.Argument(..., help="CAD model: STL, PLY or OBJ."),
    output: Optional[Path] = typer.Option(None, "-o", "--output", help="Database file (default templates/<part>.h5)."),
    units: Units = typer.Option(Units.mm, help="Units of the CAD file."),
    sphere: Sphere = typer.Option(Sphere.upper, help="Viewpoints over the upper hemisphere or the full sphere."),
    level: int = typer.Option(2, help="Icosphere subdivision level (2: ~15 deg between viewpoints)."),
    distances: Optional[str] = typer.Option(None, help="Comma-separated camera distances in metres (default: from the part's size)."),
    inplane_step: float = typer.Option(15.0, help="In-plane rotation step (degrees)."),
    inplane_range: float = typer.Option(30.0, help="In-plane rotations span -range..+range (degrees); 180 = full circle."),
    features: int = typer.Option(63, help="Features per template at full resolution (half as many per coarser pyramid level)."),
    camera: Optional[Path] = typer.Option(None, help="Training camera (BOP camera.json); default 640x480."),
    workers: Optional[int] = typer.Option(None, help="Parallel processes (default: all cores)."),
    progress: bool = typer.Option(True, help="Show a progress bar."),
):
    """Render MODEL over a viewing sphere and store its LINE-2D templates in an HDF5 database."""
    from .camera import DEFAULT_CAMERA, load_camera
    from .features import FeatureParams
    from .train import TrainConfig, train as run_train

    try:
        dist = _parse_floats(distances, "--distances") if distances else None
        if features < 8:
            raise InputError(f"--features: need at least 8 features per template, got {features}")
        if level < 0 or level > 5:
            raise InputError(f"--level: expected 0..5, got {level}")
        cam = load_camera(camera) if camera else DEFAULT_CAMERA
        cfg = TrainConfig(level=level, sphere=sphere.value, distances=dist, inplane_step_deg=inplane_step,
                          inplane_range_deg=inplane_range, units=units.value, camera=cam,
                          features=FeatureParams(num_features=features),
                          min_features=min(16, features))
        out = output or Path("templates") / f"{model.stem}.h5"
        res = run_train(model, cfg, out, workers=workers, progress=progress, log=typer.echo)
    except InputError as e:
        _fail(str(e))
    dropped = f" ({res.n_dropped} views with too few features left out)" if res.n_dropped else ""
    typer.echo(f"wrote {res.path}: {len(res.db)} templates{dropped} in {res.seconds:.1f} s "
               f"({res.templates_per_s:.1f} templates/s)")


@app.command()
def detect(
    image: Path = typer.Argument(..., help="PNG or JPEG image, colour or grey, any size."),
    db: List[Path] = typer.Option(..., "--db", help="Template database (repeat for several parts)."),
    camera: Optional[Path] = typer.Option(None, help="Test camera (BOP camera.json); default the training camera."),
    threshold: float = typer.Option(70.0, help="Minimum score, 0-100."),
    top: int = typer.Option(10, "--top", help="Detections kept at most, best first."),
    rank: str = typer.Option("significance", help="Order finds by 'significance' (above chance) or by "
                             "'score' (plain LINE-2D; with --no-refine: detection JSON format 1)."),
    refine: bool = typer.Option(True, "--refine/--no-refine", help="Refine and verify the best finds' poses "
                                "(detection JSON format 3); --no-refine: coarse poses only (format 2)."),
    json_out: Optional[Path] = typer.Option(None, "--json", help="Write the detection JSON here instead of stdout."),
    overlay: Optional[Path] = typer.Option(None, help="Draw the detections into this PNG."),
):
    """Find trained parts in IMAGE: box, score, coarse and refined 6D pose per find (detection JSON)."""
    import json

    from .camera import load_camera
    from .detect import DetectParams, Detector, detect as run_detect
    from .formats import detections_record, write_json_atomic

    try:
        if not 0.0 <= threshold <= 100.0:
            raise InputError(f"--threshold: expected 0..100, got {threshold:g}")
        if top < 1:
            raise InputError(f"--top: expected at least 1, got {top}")
        if rank not in ("significance", "score"):
            raise InputError(f"--rank: expected 'significance' or 'score', got {rank!r}")
        img = read_image(image)
        cam = load_camera(camera) if camera else None
        detector = Detector(db, DetectParams(threshold=threshold, top_k=top, rank=rank, refine=refine)).warm_up()
        dets, ms = run_detect(img, detector, cam)
        cam_used = cam or detector.parts[0].db.camera
        record = detections_record(image.name, img.shape, cam_used, dets, ms, rank, refine)
        if json_out:
            write_json_atomic(record, json_out)
        else:
            typer.echo(json.dumps(record, indent=1))
        if overlay:
            write_overlay(overlay, img, dets, cam_used, detector)
    except InputError as e:
        _fail(str(e))
    if json_out or overlay:
        typer.echo(f"{len(dets)} detection(s) in {ms:.1f} ms" + (f" -> {json_out}" if json_out else ""), err=True)


def read_image(path):
    """Read a PNG/JPEG as RGB (or grey) uint8; InputError when it cannot be read."""
    import cv2

    from .detect import as_rgb

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: image not found")
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None or img.size == 0:
        raise InputError(f"{path}: not a readable image (expected PNG or JPEG)")
    if img.ndim == 3 and img.shape[2] >= 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB if img.shape[2] == 4 else cv2.COLOR_BGR2RGB)
    try:
        return as_rgb(img)
    except InputError as e:
        raise InputError(f"{path}: {e}") from None


def write_overlay(path, img, dets, camera, detector):
    """Draw detections into a PNG (written atomically)."""
    import cv2

    from .atomic import atomic_output
    from .overlay import draw_detections

    models = {p.db.name: (p.db.model_surface, p.db.diameter) for p in detector.parts}
    out = draw_detections(img, dets, camera, models)
    with atomic_output(path, suffix=".png") as tmp:
        if not cv2.imwrite(str(tmp), cv2.cvtColor(out, cv2.COLOR_RGB2BGR)):
            raise InputError(f"{path}: cannot write overlay image")


@app.command()
def fuse(
    measurements: Path = typer.Argument(..., help="Measurements JSONL (one step per line)."),
    workspace: Path = typer.Option(..., "--workspace", help="Workspace JSON: cameras and noise model."),
    output: Path = typer.Option(..., "-o", "--output", help="Estimates JSONL to write."),
    truth: Optional[Path] = typer.Option(None, help="True T_base_obj (JSON 4x4): print Table II."),
    plot: Optional[Path] = typer.Option(None, help="Draw Figures 6-7 (position, quaternion over time) here."),
    object_name: Optional[str] = typer.Option(None, "--object", help="Track only this object's detections."),
    gate: float = typer.Option(22.46, help="Mahalanobis gate (chi-square, 6 dof); 0 disables gating."),
    score_exponent: float = typer.Option(1.0, help="Sigmas scale by (100 / score) ** this; 0 ignores scores."),
):
    """Estimate the object's pose over time from several cameras: estimators I, II and their fusion."""
    import numpy as np

    from .estimation.estimators import EstimatorParams
    from .estimation.report import format_table_ii, plot_run, table_ii
    from .estimation.run import run_estimation
    from .formats import estimate_record, read_measurements, write_jsonl_atomic
    from .workspace import load_workspace

    try:
        ws = load_workspace(workspace)
        steps = read_measurements(measurements, cameras=set(ws.cameras))
        if ws.hand:
            missing = next((s for s in steps if s.T_base_hand is None), None)
            if missing is not None:
                raise InputError(f"{measurements}: step k={missing.k} has no T_base_hand "
                                 f"(the workspace has an eye-in-hand camera)")
        T_true = _read_truth(truth) if truth else None
        params = EstimatorParams(gate_chi2=gate if gate > 0 else float("inf"), score_exponent=score_exponent)
        est, base, hand = run_estimation(steps, ws, params, object_name)
        write_jsonl_atomic([estimate_record(e.k, e.stamp, e.as_dict()) for e in est], output)
    except InputError as e:
        _fail(str(e))
    n_rej = sum(f.filter.n_rejected for f in (base, hand) if f is not None)
    typer.echo(f"wrote {output}: {len(est)} steps, {n_rej} detection(s) rejected by the gate")
    if T_true is not None:
        typer.echo(format_table_ii(table_ii(est, T_true)))
    if plot:
        plot_run(est, T_true if T_true is not None else np.full((4, 4), np.nan), plot)
        typer.echo(f"wrote {plot}")


def _read_truth(path):
    import numpy as np

    from .errors import read_json
    from .frames import check_rigid

    data = read_json(path, "truth file")
    try:
        return check_rigid(np.asarray(data, dtype=float), f"{path}", 1e-4)
    except (TypeError, ValueError) as e:
        raise InputError(f"{path}: expected a JSON 4x4 rigid transform T_base_obj ({e})") from None


@app.command()
def info(db: Path = typer.Argument(..., help="A template database from 'tmpl train'.")):
    """Print what a template database holds."""
    from .templates import load_db

    try:
        d = load_db(db)
    except InputError as e:
        _fail(str(e))
    typer.echo(describe_db(d))


def describe_db(d):
    """A human-readable summary of a TemplateDB (several lines)."""
    import numpy as np

    m, s, f = d.meta, d.meta["sampling"], d.meta["features"]
    counts = [np.array([len(a) for a in lvl]) for lvl in d.features]
    cam = d.camera
    lines = [
        f"database     {d.path}  (format {m['format']}, written by tmpl {m['tmpl_version']} on {m['created']})",
        f"part         {d.name}  from {m['model_file']} ({m['model_units']}), sha256 {m['model_sha256'][:16]}...",
        f"diameter     {d.diameter * 1000:.1f} mm; {len(d.model_vertices)} vertices kept for overlays",
        f"camera       {cam.width}x{cam.height}, fx {cam.fx:.2f} fy {cam.fy:.2f} cx {cam.cx:.2f} cy {cam.cy:.2f}",
        f"sampling     icosphere level {s['level']} ({s['sphere']}), distances "
        f"{', '.join(f'{x:.3f}' for x in s['distances_m'])} m, in-plane +-{s['inplane_range_deg']:g} deg "
        f"step {s['inplane_step_deg']:g}",
        f"templates    {len(d)} ({len(np.unique(d.viewpoint_index))} viewpoints x "
        f"{len(np.unique(d.distance_index))} distances x {len(np.unique(d.inplane_index))} in-plane)",
        f"features     {f['num_features']} per template and level, thresholds {f['weak_threshold']:g}/"
        f"{f['strong_threshold']:g}, blur {f['blur_ksize']}",
    ]
    for level, c in enumerate(counts):
        lines.append(f"  level {level}    {c.mean():.1f} features per template (min {c.min()}, max {c.max()})")
    if d.contour_points is None:
        lines.append("contours     none (format 1: detections are not refined; retrain to refine them)")
    else:
        n = np.array([len(p) for p in d.contour_points])
        lines.append(f"contours     {n.mean():.1f} points per template (min {n.min()}, max {n.max()}) for refinement")
    return "\n".join(lines)


def _parse_floats(text, name):
    try:
        vals = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise InputError(f"{name}: expected comma-separated numbers, got {text!r}") from None
    if not vals:
        raise InputError(f"{name}: no values given")
    return tuple(vals)


def main():
    """Console-script entry point."""
    warnings.showwarning = _warn_line
    try:
        app()
    except KeyboardInterrupt:
        typer.echo("tmpl: interrupted", err=True)
        sys.exit(130)


if __name__ == "__main__":
    main()
