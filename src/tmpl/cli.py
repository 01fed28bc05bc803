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
from typer.core import TyperGroup

from . import interrupt
from .cluster import check_executor
from .errors import InputError
from .images import read_image
from .estimation.estimators import EstimatorParams
from .pipeline import TrackParams
from .sim.cell3d import CellConfig
from .sim.servo import ServoConfig


class OneLineErrors(TyperGroup):
    """The command group, printing a bad option or argument as one line, as InputError is printed.

    Click would print a usage box of five or six lines for ``--level abc`` or a missing argument;
    here every :class:`click.UsageError` becomes ``tmpl: error: <command>: <message>`` on stderr and
    exit status 2.  This class is the app's ``cls``, so it holds for the console script, ``python -m
    tmpl.cli`` and ``typer.testing.CliRunner`` alike.
    """

    def main(self, args=None, prog_name=None, complete_var=None, standalone_mode=True, **extra):
        try:
            from typer._click import exceptions as cx  # typer >= 0.20 vendors click
        except ImportError:  # pragma: no cover - older typer on click
            from click import exceptions as cx

        words = sys.argv[1:] if args is None else list(args)
        empty = _empty_argument(words)
        if empty is not None:
            if not standalone_mode:
                raise cx.UsageError(empty)
            typer.echo(f"tmpl: error: {empty}", err=True)
            sys.exit(2)
        try:
            rv = super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        except getattr(cx, "NoArgsIsHelpError", ()) as e:
            if not standalone_mode:
                raise
            e.show()  # `tmpl` alone: the help text, as before
            sys.exit(e.exit_code)
        except cx.UsageError as e:
            if not standalone_mode:
                raise
            cmd = f"{e.ctx.info_name}: " if e.ctx is not None and e.ctx.parent is not None else ""
            typer.echo(f"tmpl: error: {cmd}{' '.join(e.format_message().split())}", err=True)
            sys.exit(2)
        except cx.ClickException as e:
            if not standalone_mode:
                raise
            typer.echo(f"tmpl: error: {' '.join(e.format_message().split())}", err=True)
            sys.exit(e.exit_code)
        except typer.Abort:
            if not standalone_mode:
                raise
            typer.echo("Aborted!", err=True)
            sys.exit(1)
        if not standalone_mode:
            return rv
        sys.exit(rv if isinstance(rv, int) else 0)


def _empty_argument(args):
    """The message for the first empty command-line word, or None.

    No tmpl argument or option takes an empty value, and a path given as ``''`` would otherwise read
    as the current folder (``Path('')`` is ``.``), so that ``--dataset ''`` reported a missing split
    in ``.`` instead of the empty name.
    """
    for i, a in enumerate(args):
        if a == "--":
            return None
        if a.startswith("--") and a.endswith("=") and len(a) > 3:
            return f"{a[:-1]}: empty value"
        if a == "":
            prev = args[i - 1] if i else ""
            return f"{prev}: empty value" if prev.startswith("-") else f"empty argument after '{prev}'"
    return None


app = typer.Typer(cls=OneLineErrors, add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="Find untextured parts from their CAD models and estimate their pose with several cameras.")


class Units(str, Enum):
    mm = "mm"
    cm = "cm"
    m = "m"


class Sphere(str, Enum):
    upper = "upper"
    full = "full"


class ExecutorName(str, Enum):
    local = "local"
    ray = "ray"


_EXECUTOR_HELP = "Where the work runs: 'local' processes, or 'ray' (a local Ray instance, or --address)."
_ADDRESS_HELP = "With --executor ray: the Ray cluster to join (e.g. ray://head:10001, auto)."


def _fail(msg, limit=1000):
    """Print ``tmpl: error: msg`` as one line (control characters of file names escaped, at most
    `limit` characters) and exit with status 2."""
    interrupt.check()  # an error that an interrupt, swallowed by a dependency, caused: report the interrupt
    text = "".join(c if c.isprintable() else repr(c)[1:-1] for c in str(msg))
    typer.echo(f"tmpl: error: {text if len(text) <= limit else text[:limit] + '...'}", err=True)
    raise typer.Exit(2)


def _warn_line(message, category, filename, lineno, file=None, line=None):
    print(f"tmpl: warning: {message}", file=sys.stderr)


@app.command()
def train(
    models: List[Path] = typer.Argument(..., metavar="MODEL", help="CAD models: STL, PLY or OBJ (several: a catalogue)."),
    output: Optional[Path] = typer.Option(None, "-o", "--output", help="Database file (default templates/<part>.h5); "
                                          "only with one part."),
    output_dir: Path = typer.Option(Path("templates"), "--output-dir", help="Folder of the databases <part>.h5 "
                                    "(without -o)."),
    units: Units = typer.Option(Units.mm, help="Units of the CAD file."),
    sphere: Sphere = typer.Option(Sphere.upper, help="Viewpoints over the upper hemisphere or the full sphere."),
    level: int = typer.Option(2, help="Icosphere subdivision level (2: ~15 deg between viewpoints)."),
    distances: Optional[str] = typer.Option(None, help="Comma-separated camera distances in metres (default: from the part's size)."),
    inplane_step: float = typer.Option(15.0, help="In-plane rotation step (degrees)."),
    inplane_range: float = typer.Option(30.0, help="In-plane rotations span -range..+range (degrees); 180 = full circle."),
    features: int = typer.Option(63, help="Features per template at full resolution (half as many per coarser pyramid level)."),
    camera: Optional[Path] = typer.Option(None, help="Training camera (BOP camera.json); default 640x480."),
    workers: Optional[int] = typer.Option(None, help="Parallel processes (default: all cores); with --executor ray, "
                                          "the CPUs of a local Ray instance."),
    progress: bool = typer.Option(True, help="Show a progress bar."),
    executor: ExecutorName = typer.Option(ExecutorName.local, help=_EXECUTOR_HELP),
    address: Optional[str] = typer.Option(None, help=_ADDRESS_HELP),
):
    """Render each MODEL over a viewing sphere and store its LINE-2D templates in an HDF5 database.

    Several models (or --executor ray): a catalogue, one line per part; a part whose database is \
up to date (same model sha256 and parameters) is skipped; exit status 0 when every part was written \
or up to date, 2 when any failed (one line each; the others are trained). A missing or unreadable \
MODEL stops the run before anything is trained.
    """
    from .camera import DEFAULT_CAMERA, load_camera
    from .checks import integer, number
    from .features import FeatureParams
    from .train import TrainConfig, train as run_train

    try:
        dist = _parse_floats(distances, "--distances", 0.0, 1e3, lo_open=True) if distances else None
        integer(features, "--features (features per template)", 8, 4096)
        integer(level, "--level", 0, 5)
        number(inplane_step, "--inplane-step (degrees)", 0.0, 360.0, lo_open=True)
        number(inplane_range, "--inplane-range (degrees)", 0.0, 180.0)
        if workers is not None:
            from .train import default_workers

            integer(workers, f"--workers (this machine has {default_workers()} cores)", 1, 4 * default_workers())
        cam = load_camera(camera) if camera else DEFAULT_CAMERA
        cfg = TrainConfig(level=level, sphere=sphere.value, distances=dist, inplane_step_deg=inplane_step,
                          inplane_range_deg=inplane_range, units=units.value, camera=cam,
                          features=FeatureParams(num_features=features),
                          min_features=min(16, features))
        if len(models) > 1 or executor is not ExecutorName.local or address is not None:
            check_executor(executor.value, address)
            return _train_catalogue(models, output, output_dir, cfg, executor.value, address, workers, progress, camera)
        model = models[0]
        out = output or output_dir / f"{model.stem}.h5"
        res = run_train(model, cfg, out, workers=workers, progress=progress, log=typer.echo,
                        inputs={"camera file": camera})
    except InputError as e:
        _fail(str(e))
    dropped = f" ({res.n_dropped} views with too few features left out)" if res.n_dropped else ""
    typer.echo(f"wrote {res.path}: {len(res.db)} templates{dropped} in {res.seconds:.1f} s "
               f"({res.templates_per_s:.1f} templates/s)")


def _train_catalogue(models, output, output_dir, cfg, executor, address, workers, progress, camera):
    """`tmpl train A.stl B.stl ...`: one line per part, exit status 2 when any failed."""
    from .cluster import make_executor
    from .train import catalogue_outputs, train_catalogue

    if output is not None and len(models) > 1:
        raise InputError(f"-o: only with one part ({len(models)} given); a catalogue writes "
                         f"--output-dir/<part>.h5 (default templates/)")
    outputs = [output] if output is not None else catalogue_outputs(models, output_dir)

    def report(o):
        if o.ok:
            typer.echo(o.line())
        else:
            typer.echo(f"tmpl: error: {o.line()}", err=True)

    with make_executor(executor, workers, address) as ex:
        outcomes = train_catalogue(models, cfg, outputs, ex, progress, on_part=report, inputs={"camera file": camera})
    failed = sum(not o.ok for o in outcomes)
    if failed:
        if len(outcomes) > 1:  # one part: its error line says it all (one line, exit 2)
            typer.echo(f"tmpl: {failed} of {len(outcomes)} parts failed; the others are written or up to date",
                       err=True)
        raise typer.Exit(2)


@app.command()
def detect(
    image: Optional[Path] = typer.Argument(None, help="PNG or JPEG image, colour or grey, any size (or --dataset)."),
    db: List[Path] = typer.Option(..., "--db", help="Template database (repeat for several parts)."),
    camera: Optional[Path] = typer.Option(None, help="Test camera (BOP camera.json); default the training camera."),
    threshold: float = typer.Option(70.0, help="Minimum score, 0-100."),
    top: int = typer.Option(10, "--top", help="Detections kept at most, best first."),
    rank: str = typer.Option("significance", help="Order finds by 'significance' (above chance) or by "
                             "'score' (plain LINE-2D; with --no-refine: detection JSON format 1)."),
    refine: bool = typer.Option(True, "--refine/--no-refine", help="Refine and verify the best finds' poses "
                                "(detection JSON format 3); --no-refine: coarse poses only (refined fields null)."),
    json_out: Optional[Path] = typer.Option(None, "--json", help="Write the detection JSON here instead of stdout."),
    overlay: Optional[Path] = typer.Option(None, help="Draw the detections into this PNG."),
    dataset: Optional[Path] = typer.Option(None, "--dataset", help="Detect every target image of this BOP "
                                           "dataset instead of IMAGE: a BOP19 results CSV (see -o)."),
    split: str = typer.Option("test", help="With --dataset: the split folder."),
    targets: Optional[Path] = typer.Option(None, help="With --dataset: targets JSON (default DATASET/test_targets_bop19.json)."),
    obj_map: Optional[List[str]] = typer.Option(None, "--obj-map", help="With --dataset: NAME=ID, the BOP obj_id "
                                                "of database NAME (default: databases named obj_NNNNNN)."),
    output: Optional[str] = typer.Option(None, "-o", "--output", help="With --dataset: results CSV, or a folder "
                                         "(an existing one, or a name ending in /) for METHOD_DATASET-SPLIT.csv "
                                         "(BOP's name); also writes the BOP22 2D-detection JSON beside it."),
    executor: ExecutorName = typer.Option(ExecutorName.local, help="With --dataset: " + _EXECUTOR_HELP
                                          + " 'ray': one task per image."),
    address: Optional[str] = typer.Option(None, help=_ADDRESS_HELP),
    verified_only: bool = typer.Option(False, "--verified-only", help="With --dataset: write only the refined "
                                       "poses that pass verification (default: the unverified refined poses too, "
                                       "scored below every verified one: score >= 2 verified, 1-2 not; see "
                                       "docs/formats.md)."),
):
    """Find trained parts in IMAGE: box, score, coarse and refined 6D pose per find (detection JSON)."""
    import json

    if dataset is not None:
        if image is not None:
            _fail(f"detect: give an IMAGE or --dataset, not both (got {image} and --dataset {dataset})")
        try:
            check_executor(executor.value, address)
        except InputError as e:
            _fail(str(e))
        return _detect_dataset(dataset, split, targets, db, obj_map, output, threshold, top, rank, refine,
                               executor.value, address, verified_only)
    if image is None:
        _fail("detect: give an IMAGE or --dataset")
    if verified_only:
        _fail("--verified-only: only with --dataset (a single image's detection JSON carries 'verified')")
    if executor is not ExecutorName.local or address is not None:
        _fail("--executor/--address: only with --dataset (one image is detected here)")
    for option, given in (("-o", output is not None), ("--targets", targets is not None), ("--obj-map", bool(obj_map)),
                          ("--split", split != "test")):
        if given:  # silently ignored, a user would look for a file that was never written
            _fail(f"{option}: only with --dataset (one image's detections go to --json OUT.json or stdout)")

    from .camera import load_camera
    from .checks import integer, number
    from .detect import DetectParams, Detector, detect as run_detect
    from .formats import detections_record, write_json
    from .outputs import OutputPlan
    from .templates import check_distinct_databases

    try:
        number(threshold, "--threshold", 0.0, 100.0)
        integer(top, "--top", 1, 10000)
        if rank not in ("significance", "score"):
            raise InputError(f"--rank: expected 'significance' or 'score', got {rank!r}")
        check_distinct_databases(db)
        plan = OutputPlan({"image": image, "camera file": camera, "database": list(db)})
        plan.add("--json", json_out).add("--overlay", overlay, kind="cv2-image").check()
        img = read_image(image)
        cam = load_camera(camera) if camera else None
        if cam is not None:
            cam.check_image(img.shape, f"{image} with --camera {camera}")
        detector = Detector(db, DetectParams(threshold=threshold, top_k=top, rank=rank, refine=refine))
        check_distinct_databases(db, [p.db for p in detector.parts])
        if cam is None:
            _check_training_cameras(image, img.shape, detector)
        dets, ms = run_detect(img, detector.warm_up(), cam)
        cam_used = cam or detector.parts[0].db.camera
        record = detections_record(image.name, img.shape, cam_used, dets, ms, rank, refine)
        plan.write({json_out: json_out and (lambda tmp: write_json(record, tmp)),
                    overlay: overlay and (lambda tmp: write_overlay(tmp, img, dets, cam_used, detector))})
        if not json_out:
            typer.echo(json.dumps(record, indent=1))
    except InputError as e:
        _fail(str(e))
    if json_out or overlay:
        typer.echo(f"{len(dets)} detection(s) in {ms:.1f} ms" + (f" -> {json_out}" if json_out else ""), err=True)


def _check_training_cameras(image, shape, detector):
    """Without --camera the poses use each database's training camera: it must fit the image."""
    h, w = shape[:2]
    for p in detector.parts:
        c = p.db.camera
        if (c.width, c.height) != (w, h):
            raise InputError(f"{image}: image is {w}x{h} pixels but {p.db.path} was trained with a "
                             f"{c.width}x{c.height} camera; give the test camera with --camera")


def _detect_dataset(dataset, split, targets, db, obj_map, output, threshold, top, rank, refine, executor="local",
                    address=None, verified_only=False):
    """`tmpl detect --dataset`: every target image of a BOP split into one results CSV."""
    from .dataset.bop import BopSplit, read_targets, write_results_file
    from dataclasses import replace

    from .dataset.run import DatasetDetectConfig, detect_dataset, object_ids, parse_obj_map, results_path
    from .detect import Detector
    from .formats import write_json
    from .outputs import OutputPlan
    from .templates import check_distinct_databases

    try:
        if output is None:
            raise InputError("detect --dataset: give -o RESULTS.csv (or a folder)")
        path = results_path(output, dataset, split)
        check_distinct_databases(db)
        sp = BopSplit(dataset, split)
        files, folders = sp.input_paths()
        plan = OutputPlan({"targets file": targets, "database": list(db), "dataset file": files},
                          {"dataset's scene or models folder": folders})
        plan.add("-o", path).add("-o (2D detections)", path.with_suffix(".json")).check()
        tg = read_targets(targets) if targets else sp.targets()
        cfg = replace(DatasetDetectConfig(), keep_unverified=not verified_only)
        detector = Detector(db, cfg.detect_params(threshold=threshold, top_k=top, rank=rank, refine=refine))
        check_distinct_databases(db, [p.db for p in detector.parts])
        ids = object_ids([p.db.name for p in detector.parts], parse_obj_map(obj_map))
        with _dataset_executor(executor, address) as ex:
            ests, boxes = detect_dataset(sp, detector if ex else detector.warm_up().detect, ids, tg, ranking=rank,
                                         progress=True, executor=ex, per_object=cfg.per_object)
        plan.write({path: lambda tmp: write_results_file(ests, tmp),
                    path.with_suffix(".json"): lambda tmp: write_json(boxes, tmp)})
    except InputError as e:
        _fail(str(e))
    n_im = len({(e.scene_id, e.im_id) for e in ests})
    typer.echo(f"wrote {path}: {len(ests)} estimates in {n_im} of {len({(t.scene_id, t.im_id) for t in tg})} "
               f"images (and {path.with_suffix('.json').name})")


def _nothing():
    from contextlib import nullcontext

    return nullcontext(None)


def _dataset_executor(name, address):
    """Per-image work: None (this process, as always) for 'local', a Ray executor for 'ray'."""
    from .cluster import make_executor

    return _nothing() if name == "local" else make_executor(name, None, address)


def write_overlay(path, img, dets, camera, detector):
    """Draw detections into an image file (the format from its suffix), directly: the caller stages it."""
    import cv2

    from .overlay import draw_detections

    models = {p.db.name: (p.db.model_surface, p.db.diameter) for p in detector.parts}
    out = draw_detections(img, dets, camera, models)
    if not cv2.imwrite(str(path), cv2.cvtColor(out, cv2.COLOR_RGB2BGR)):
        raise OSError(f"cannot write an image to {path}")


_ESTIMATOR = EstimatorParams()  # option defaults come from the dataclasses
_CELL = CellConfig()


@app.command()
def fuse(
    measurements: Path = typer.Argument(..., help="Measurements JSONL (one step per line)."),
    workspace: Path = typer.Option(..., "--workspace", help="Workspace JSON: cameras and noise model."),
    output: Path = typer.Option(..., "-o", "--output", help="Estimates JSONL to write."),
    truth: Optional[Path] = typer.Option(None, help="True T_base_obj (JSON 4x4): print Table II."),
    plot: Optional[Path] = typer.Option(None, help="Draw Figures 6-7 (position, quaternion over time) here."),
    object_name: Optional[str] = typer.Option(None, "--object", help="Track only this object's detections."),
    gate: float = typer.Option(_ESTIMATOR.gate_chi2, help="Mahalanobis gate (chi-square, 6 dof); 0 disables gating."),
    score_exponent: float = typer.Option(_ESTIMATOR.score_exponent,
                                         help="Sigmas scale by (100 / score) ** this (detections without a "
                                              "significance); 0 ignores scores."),
):
    """Estimate the object's pose over time from several cameras: estimators I, II and their fusion."""
    import numpy as np

    from .checks import number
    from .estimation.estimators import EstimatorParams
    from .estimation.report import format_table_ii, plot_run, table_ii
    from .estimation.run import run_estimation
    from .formats import estimate_record, read_measurements, write_jsonl
    from .outputs import OutputPlan
    from .workspace import load_workspace

    try:
        number(gate, "--gate (chi-square, 0 disables gating)", 0.0, 1e6)
        number(score_exponent, "--score-exponent", 0.0, 4.0)
        plan = OutputPlan({"measurements file": measurements, "workspace file": workspace, "truth file": truth})
        plan.add("-o", output).add("--plot", plot, kind="matplotlib").check()
        ws = load_workspace(workspace)
        steps = read_measurements(measurements, cameras=set(ws.cameras), require_hand=ws.hand is not None)
        _check_object(object_name, steps, measurements)
        T_true = _read_truth(truth) if truth else None
        params = EstimatorParams(gate_chi2=gate if gate > 0 else float("inf"), score_exponent=score_exponent)
        est, base, hand = run_estimation(steps, ws, params, object_name)
        records = [estimate_record(e.k, e.stamp, e.as_dict()) for e in est]
        T_plot = T_true if T_true is not None else np.full((4, 4), np.nan)
        plan.write({output: lambda tmp: write_jsonl(records, tmp),
                    plot: plot and (lambda tmp: plot_run(est, T_plot, tmp))})
    except InputError as e:
        _fail(str(e))
    n_rej = sum(f.filter.n_rejected for f in (base, hand) if f is not None)
    typer.echo(f"wrote {output}: {len(est)} steps, {n_rej} detection(s) rejected by the gate")
    if T_true is not None:
        typer.echo(format_table_ii(table_ii(est, T_true)))
    if plot:
        typer.echo(f"wrote {plot}")


@app.command()
def simulate(
    part: Path = typer.Argument(..., help="The part's CAD file (STL, PLY or OBJ)."),
    output: Path = typer.Option(..., "-o", "--output", help="Recording folder to write (BOP layout)."),
    workspace: Optional[Path] = typer.Option(None, "--workspace", help="Cameras and noise model (default: the paper's three cameras)."),
    steps: int = typer.Option(_CELL.steps, help="Time steps (one image per camera each)."),
    rate: float = typer.Option(_CELL.rate_hz, help="Camera rate (Hz)."),
    start: float = typer.Option(_CELL.start_m, help="The eye-in-hand camera's distance to the part at the first step (m)."),
    end: float = typer.Option(_CELL.end_m, help="... and at the last step (m)."),
    distractors: Optional[str] = typer.Option(None, help="Comma-separated CAD files of distractor parts."),
    table_image: Optional[Path] = typer.Option(None, help="A photograph for the table top (PNG or JPEG)."),
    table: str = typer.Option(_CELL.table, help="The table top without a photograph: 'wood' or 'plain'."),
    units: Units = typer.Option(Units.mm, help="Units of the CAD files."),
    image_format: str = typer.Option(_CELL.image_format, help="Image files: 'jpg' or 'png'."),
    seed: int = typer.Option(_CELL.seed, help="Random seed (pose on the table, wobble, noise, arm error)."),
    progress: bool = typer.Option(True, help="Show a progress bar."),
):
    """Render a cell (table, the part in a stable pose, distractors) seen by an approaching eye-in-hand
    camera and fixed cameras, and write it as a recording with truth."""
    from dataclasses import replace

    from .sim.cell3d import simulate_cell
    from .workspace import load_workspace

    try:
        ws = load_workspace(workspace) if workspace else None
        photo = read_image(table_image) if table_image else None
        others = _parse_paths(distractors)
        cfg = replace(_CELL, steps=steps, rate_hz=rate, start_m=start, end_m=end, seed=seed, image_format=image_format,
                      table=table)
        res = simulate_cell(part, output, cfg, ws, others, photo, units.value, progress)
    except InputError as e:
        _fail(str(e))
    typer.echo(f"wrote {res.path}: {res.steps} steps x {len(res.cameras)} cameras ({', '.join(res.cameras)}) "
               f"in {res.seconds:.1f} s")


@app.command()
def track(
    recording: Path = typer.Argument(..., help="Recording folder (BOP layout, CONVENTIONS.md)."),
    db: List[Path] = typer.Option(..., "--db", help="Template database (repeat for several parts; the first is tracked)."),
    workspace: Optional[Path] = typer.Option(None, "--workspace", help="Workspace JSON (default RECORDING/workspace.json)."),
    output: Path = typer.Option(..., "-o", "--output", help="Estimates JSONL to write."),
    measurements: Optional[Path] = typer.Option(None, "--measurements", help="Write the measurements fed to the filters here (JSONL for tmpl fuse)."),
    truth: bool = typer.Option(False, "--truth", help="Print Table II and each camera's measurement error from the recording's truth."),
    plot: Optional[Path] = typer.Option(None, help="Draw Figures 6-7 here (with --truth: beside the truth)."),
    object_name: Optional[str] = typer.Option(None, "--object", help="The part to track (default: the first database's)."),
    progress: bool = typer.Option(True, help="Show a progress bar."),
    camera_workers: int = typer.Option(1, help="Detect each step's cameras in parallel on this many worker "
                                       "processes (1: one after another, here)."),
    executor: ExecutorName = typer.Option(ExecutorName.local, help="With --camera-workers > 1: " + _EXECUTOR_HELP),
    address: Optional[str] = typer.Option(None, help=_ADDRESS_HELP),
    calibrate: Optional[Path] = typer.Option(None, "--calibrate", help="Write the workspace with each camera's sigmas calibrated on this run against the truth (implies --truth)."),
    follow: bool = typer.Option(TrackParams().follow, help="Track by refinement: refine a tracked fixed camera's part from its predicted pose, searching its region only every few steps or where that fails verification (TrackParams.follow)."),
):
    """Track a part through a multi-camera recording: detection per camera, estimators I and II, fusion."""
    from dataclasses import replace

    from .cluster import make_executor
    from .pipeline import track_command

    try:
        check_executor(executor.value, address)
        from .checks import integer

        integer(camera_workers, "--camera-workers", 1, 64)
        parallel = camera_workers > 1 or executor is not ExecutorName.local
        workers = camera_workers if camera_workers > 1 else None  # ray alone: every core of a local instance
        warn = _WarningLines()
        with make_executor(executor.value, workers, address) if parallel else _nothing() as ex:
            res = track_command(recording, db, workspace, output, measurements, truth, object_name, progress,
                                warn, plot=plot, executor=ex, calibrate=calibrate,
                                params=replace(TrackParams(), follow=follow))
    except InputError as e:
        _fail(str(e))
    warn.close()
    typer.echo(res.summary)


class _WarningLines:
    """Print a run's warnings (``tmpl: warning: ...``), the first `limit` of them: a camera without
    images warned at every step, thousands of lines over the summary; the rest are counted in one line."""

    def __init__(self, limit=20):
        self.limit, self.n = limit, 0

    def __call__(self, msg):
        self.n += 1
        if self.n <= self.limit:
            typer.echo(f"tmpl: warning: {msg}", err=True)

    def close(self):
        if self.n > self.limit:
            typer.echo(f"tmpl: warning: {self.n - self.limit} more warnings not shown ({self.n} in all)", err=True)


_SERVO = ServoConfig()


@app.command()
def servo(
    part: Path = typer.Argument(..., help="The part's CAD file (STL, PLY or OBJ; mm)."),
    db: List[Path] = typer.Option(..., "--db", help="The part's template database (trained with the hand camera, 320x240)."),
    output: Path = typer.Option(Path("out/servo"), "-o", "--output", help="Folder for summary.json, trials.jsonl, errors.png, montage.png."),
    trials: int = typer.Option(_SERVO.trials, help="Trials (each its own seeded world)."),
    seed: int = typer.Option(_SERVO.seed, help="Seed of the first trial (trial i uses seed + i)."),
    fault: str = typer.Option(_SERVO.fault, help="none, dark-camera (a fixed camera dark for 1 s), push (the part moved 3 cm) or fk-bias (2 mm / 0.2 deg)."),
    distractors: Optional[str] = typer.Option(None, help="Comma-separated CAD files of distractor parts (mm)."),
    grasp: Optional[Path] = typer.Option(None, help="Grasp JSON (default: from the mesh, across its narrowest width, from above)."),
    rate: float = typer.Option(_SERVO.rate_hz, help="Camera and control rate of the approach (Hz)."),
):
    """Closed-loop visual servoing in simulation (pybullet): a Panda reaches the part's pre-grasp with
    PBVS on the fused pose of three cameras, then picks it; prints the success rate."""
    from dataclasses import replace

    from .checks import integer, number
    from .sim.servo import servo_command

    try:
        integer(trials, "--trials", 1, 100000)
        integer(seed, "--seed (trial i uses seed + i)", 0, 2 ** 63 - 1 - trials)
        number(rate, "--rate (Hz)", 1.0, 100.0)
        from .templates import check_distinct_databases

        check_distinct_databases(db)
        cfg = replace(_SERVO, trials=trials, seed=seed, fault=fault, rate_hz=rate)
        others = _parse_paths(distractors)
        done = lambda i, t: typer.echo(f"trial {i}: {'picked' if t.success else t.cause}"
                                       + (f", reached in {t.reached_s:.1f} s" if t.reached_s is not None else ""), err=True)
        _, lines = servo_command(part, db, output, cfg, others, grasp, done)
    except InputError as e:
        _fail(str(e))
    typer.echo("\n".join(lines))


def _check_object(name, steps, path):
    """``fuse --object NAME``: NAME must be detected somewhere in the file (a typo tracked nothing)."""
    if name is None:
        return
    names = {d.object for s in steps for d in s.detections}
    if name not in names:
        found = ", ".join(sorted(repr(n) if n else "unnamed" for n in names)) or "none"
        raise InputError(f"--object {name}: no detection of it in {path} (objects detected there: {found})")


def _read_truth(path):
    from .checks import rigid
    from .errors import read_json

    data = read_json(path, "truth file")
    try:
        return rigid(data, f"{path}", 1e-4)
    except InputError as e:
        raise InputError(f"{e} (expected a JSON 4x4 rigid transform T_base_obj)") from None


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


@app.command()
def evaluate(
    results: Path = typer.Argument(..., help="BOP19 results CSV (scene_id,im_id,obj_id,score,R,t,time)."),
    dataset: Path = typer.Option(..., "--dataset", help="BOP dataset folder (or a recording)."),
    split: str = typer.Option("test", help="Split folder of the dataset."),
    targets: Optional[Path] = typer.Option(None, help="Targets JSON (default: DATASET/test_targets_bop19.json)."),
    output: Optional[Path] = typer.Option(None, "-o", "--output", help="Scores folder (default: RESULTS without .csv)."),
    vsd: bool = typer.Option(True, help="Compute VSD where the split has depth images (slowest error)."),
    executor: ExecutorName = typer.Option(ExecutorName.local, help=_EXECUTOR_HELP + " 'ray': one task per image."),
    address: Optional[str] = typer.Option(None, help=_ADDRESS_HELP),
):
    """Score RESULTS by the BOP19 protocol (VSD, MSSD, MSPD average recalls; ADD(-S), 5cm 5deg)."""
    from .dataset.bop import BopSplit, read_results, read_targets
    from .dataset.evaluate import (EvalConfig, check_evaluation_output, evaluate as run_evaluate, format_table,
                                   write_evaluation)

    try:
        if output is None and not results.suffix:  # the default scores folder would be RESULTS itself
            raise InputError(f"{results}: a results file without a suffix (.csv): give the scores folder with -o")
        out = output or results.with_suffix("")
        check_evaluation_output(out, {"results": results, "targets": targets})
        check_executor(executor.value, address)
        sp = BopSplit(dataset, split)
        ests = read_results(results)
        tg = read_targets(targets) if targets else None
        with _dataset_executor(executor.value, address) as ex:
            ev = run_evaluate(sp, ests, tg, EvalConfig(vsd=vsd), source=str(results), progress=True, executor=ex)
        path = write_evaluation(ev, out)
    except InputError as e:
        _fail(str(e))
    typer.echo(format_table(ev.scores))
    typer.echo(f"wrote {path} ({len(ests)} estimates, {ev.seconds:.1f} s)")


@app.command("export")
def export_cmd(
    source: Path = typer.Argument(..., help="A template database (.h5), or a recording folder (recording.json)."),
    output: Optional[Path] = typer.Option(None, "-o", "--output", help="Dataset folder to write (database export)."),
    split: str = typer.Option("train_tmpl", help="Split folder name for the database's views."),
    obj_id: Optional[int] = typer.Option(None, "--obj-id", help="BOP obj_id of the part (default: from a "
                                         "database named obj_NNNNNN, else 1)."),
    model: Optional[Path] = typer.Option(None, help="The CAD model (default: its recorded name beside the database)."),
    db: Optional[List[Path]] = typer.Option(None, "--db", help="Recording export: the objects' databases (repeat)."),
):
    """Export a database's training views as a BOP split (or add models and targets to a recording)."""
    from .dataset.export import export_database, export_recording
    from .templates import check_distinct_databases

    try:
        check_distinct_databases(db or [])
        if (source / "recording.json").is_file():
            for option, given in (("-o", output is not None), ("--obj-id", obj_id is not None),
                                  ("--split", split != "train_tmpl")):
                if given:  # a recording's export writes into the recording, its objects' ids are its own
                    raise InputError(f"{option}: only with a database (a recording's models and targets are "
                                     f"written into {source})")
            tg = export_recording(source, db or [], model)
            wrote = f"{source / 'models'} and " if db else ""  # without --db only the targets are written
            typer.echo(f"wrote {wrote}{source / 'test_targets_bop19.json'} ({len(tg)} targets)"
                       + ("" if db else "; no --db: no models"))
            return
        if db:
            raise InputError(f"--db: only with a recording (a folder with recording.json); {source} is exported "
                             f"as a database")
        if output is None:
            raise InputError("export: give -o DATASET")
        if obj_id is not None and obj_id < 1:
            raise InputError(f"--obj-id: expected a positive integer, got {obj_id}")
        res = export_database(source, output, split, obj_id, model, progress=True)
    except InputError as e:
        _fail(str(e))
    i = res.info
    typer.echo(f"wrote {res.path}: {res.n_images} views of object {res.obj_id} (diameter {i.diameter * 1000:.1f} mm, "
               f"{len(i.symmetries_discrete)} discrete and {len(i.symmetries_continuous)} continuous symmetries)")


def _parse_paths(text):
    """Comma-separated file paths (``--distractors``); none for an empty or absent option."""
    return [Path(p.strip()) for p in text.split(",") if p.strip()] if text else []


def _parse_floats(text, name, lo, hi, lo_open=False):
    """Comma-separated finite numbers in [lo, hi] (open at lo where asked)."""
    from .checks import number

    try:
        vals = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise InputError(f"{name}: expected comma-separated numbers, got {text!r}") from None
    if not vals:
        raise InputError(f"{name}: no values given")
    return tuple(number(v, name, lo, hi, lo_open=lo_open) for v in vals)


def main():
    """Console-script entry point.

    SIGINT and SIGTERM end a run with one line (``tmpl: interrupted``) and status 130 or 143, its
    temporary files deleted and its workers stopped -- unless they come after the run's outputs
    were put in place: the run has then succeeded (see `tmpl.interrupt`).
    """
    interrupt.install()
    warnings.showwarning = _warn_line
    try:
        try:
            app()
        except SystemExit as e:
            if e.code in (0, None):
                interrupt.check()  # an interrupt swallowed by a dependency: the run did not finish as asked
            _flush_stdout()
            raise
        except OSError as e:
            interrupt.check()
            if not _printing_failed(e):
                raise
            _stdout_failed(e)
        except Exception:
            interrupt.check()  # e.g. trimesh half-imported after it swallowed a Ctrl-C: that Ctrl-C is the cause
            raise
    except interrupt.Interrupted as e:
        typer.echo(e.message, err=True)
        sys.exit(e.exit_status)
    finally:
        interrupt.settle()


def _printing_failed(e):
    """Whether OSError `e` came from printing to stdout (``tmpl info DB > /dev/full``: a full disk, a
    closed pipe), not from the work: the last frames of its traceback are click's ``echo``."""
    import traceback

    frames = traceback.extract_tb(e.__traceback__)[-3:]
    return any(f.name == "echo" and ("click" in f.filename or "typer" in f.filename) for f in frames)


def _stdout_failed(e):
    """One line on stderr, exit status 2, and no second traceback when Python flushes stdout at exit."""
    from .errors import one_line

    _silence_stdout()
    typer.echo(f"tmpl: error: standard output: cannot write ({one_line(e.strerror or e)})", err=True)
    sys.exit(2)


def _flush_stdout():
    """Flush stdout before exiting: a failure there (a full disk behind ``>``) is the one line of
    :func:`_stdout_failed`, not "Exception ignored" at the interpreter's exit."""
    try:
        sys.stdout.flush()
    except OSError as e:
        _stdout_failed(e)
    except (AttributeError, ValueError):  # no stdout, or closed
        pass


def _silence_stdout():
    import os

    try:
        fd = os.open(os.devnull, os.O_WRONLY)
        os.dup2(fd, sys.stdout.fileno())
        os.close(fd)
    except (OSError, AttributeError, ValueError):
        pass


if __name__ == "__main__":
    main()
