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
    features: int = typer.Option(63, help="Features per template and pyramid level."),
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
