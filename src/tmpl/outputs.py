"""All-or-nothing output: check every output of a command before any work, write them all at the end.

A command that writes several files (``detect --json A --overlay B``, ``fuse -o E --plot F``) builds
one :class:`OutputPlan`: it names the inputs and every output with the file kind it will hold.
:meth:`OutputPlan.check` refuses, before anything runs,

- an output that is the same file as an input or as another output (same path, a symlink or a
  hard link to it: ``tmpl train part.stl -o part.stl`` would replace the CAD model with HDF5),
- an output that is a directory, or whose folder cannot be created or written,
- a suffix its writer cannot write (an image format matplotlib or OpenCV lacks).

:meth:`OutputPlan.write` then stages every file as a temporary file beside its target (through
:func:`tmpl.atomic.atomic_output`, so each is atomic on its own) and renames them into place only
after every writer has succeeded: a writer that fails, a full disk (ENOSPC), an interrupt, leaves
every old file byte-identical and no temporary file behind.  The renames are one commit
(:func:`tmpl.atomic.replace_all`): a signal waits for them.  Renames within one folder do not fail
in practice; a rename that did would leave the files renamed before it in place.
"""

from __future__ import annotations

import os
from pathlib import Path

from .errors import InputError, one_line

__all__ = ["OutputPlan", "atomic_write", "same_file", "check_distinct_from", "check_folder", "check_outside", "write_failure"]


def same_file(a, b):
    """Whether paths `a` and `b` name the same file (symlinks resolved, hard links compared)."""
    a, b = Path(a), Path(b)
    try:
        if a.exists() and b.exists():
            return os.path.samefile(a, b)
    except OSError:
        pass
    return os.path.realpath(a) == os.path.realpath(b)


def check_distinct_from(output, inputs, what="output"):
    """Refuse `output` when it is the same file as one of `inputs` (an iterable of (label, path));
    `what` names the output in the message (its option)."""
    for label, p in inputs:
        if p is not None and same_file(output, p):
            raise InputError(f"{what} {output}: the same file as the {label} {p}; "
                             f"refusing to overwrite an input")


class OutputPlan:
    """Every output of one command, checked before the work and written together after it.

    Parameters
    ----------
    inputs : dict of str -> path-like or list of path-like
        The command's input files by label (``"model"``, ``"database"``...); None values are skipped.
    folders : dict of str -> list of path-like, optional
        Input folders by label (a recording's scene folders): no output may be written inside one.

    Examples
    --------
    >>> plan = OutputPlan({"image": "scene.png"})              # doctest: +SKIP
    >>> plan.add("--json", "out.json")                          # doctest: +SKIP
    >>> plan.add("--overlay", "out.png", kind="cv2-image")      # doctest: +SKIP
    >>> plan.check()                                            # doctest: +SKIP
    >>> plan.write({"out.json": write_json, "out.png": write_png})  # doctest: +SKIP
    """

    KINDS = ("any", "cv2-image", "matplotlib")

    def __init__(self, inputs, folders=None):
        self.inputs = []
        for label, p in inputs.items():
            for q in (p if isinstance(p, (list, tuple)) else [p]):
                if q is not None:
                    self.inputs.append((label, Path(q)))
        self.folders = [(label, Path(q)) for label, qs in (folders or {}).items() for q in qs]
        self.outputs = []  # (option, path, kind)

    def add(self, option, path, kind="any"):
        """Plan an output; None is ignored.  `option` names it in messages (``"-o"``, ``"--plot"``)."""
        if kind not in self.KINDS:
            raise ValueError(f"kind: expected one of {self.KINDS}, got {kind!r}")
        if path is not None:
            self.outputs.append((option, Path(path), kind))
        return self

    def check(self):
        """Refuse any planned output that could not be written, before any work is done.

        Raises
        ------
        InputError
            One line naming the option and the path.
        """
        for i, (option, path, kind) in enumerate(self.outputs):
            where = f"{option} {path}"
            check_distinct_from(path, self.inputs, option)
            check_outside(where, path, self.folders)
            for other_option, other, _ in self.outputs[:i]:
                if same_file(path, other):
                    raise InputError(f"{where}: the same file as {other_option} {other}")
            if path.is_dir():
                raise InputError(f"{where}: is a directory (expected a file name)")
            _check_suffix(where, path, kind)
            check_folder(where, path)
        return self

    def write(self, writers):
        """Write every planned output: stage all, then rename all.

        Parameters
        ----------
        writers : dict of path-like -> callable
            ``writer(tmp_path)`` writes one output's content into the temporary file it is given.
            Every planned output needs one; None entries are skipped.

        Raises
        ------
        InputError
            A writer's OSError (a full disk, a vanished folder) as one line; nothing is replaced.
        """
        from .atomic import atomic_outputs

        by_path = {Path(p): w for p, w in writers.items() if w is not None}
        planned = [(option, path) for option, path, _ in self.outputs if path in by_path]
        with atomic_outputs([path for _, path in planned]) as tmps:
            for (option, path), tmp in zip(planned, tmps):
                _run_writer(by_path[path], tmp, f"{option} {path}")
        # leaving the block renamed every staged file into place in one commit (or removed them all)
        return [path for _, path in planned]


def atomic_write(path, writer, suffix=""):
    """Write one file atomically: ``writer(tmp_path)``, then rename onto `path`.

    Like :func:`tmpl.atomic.atomic_output`, plus the writer's OSError (a full disk: ENOSPC) becomes
    one InputError line; the old file stays as it was and no temporary file is left.
    """
    from .atomic import atomic_output

    with atomic_output(path, suffix=suffix) as tmp:
        _run_writer(writer, tmp, str(path))
    return Path(path)


def _run_writer(writer, tmp, where):
    try:
        writer(tmp)
    except OSError as e:
        raise InputError(write_failure(where, e)) from None


def write_failure(where, e):
    """The one line for a writer's OSError `e` (a full disk, a file size limit) at `where`."""
    return f"{where}: cannot write output ({_reason(e)})"


def _reason(e):
    """The OS's reason for a failed write, short: h5py buries it in a long HDF5 message."""
    import re

    m = re.search(r"error message = '([^']+)'", str(e))
    return m.group(1) if m else one_line(e.strerror or e)


def check_outside(where, path, folders):
    """Refuse `path` inside one of `folders` ((label, folder) pairs: a dataset's scene folders), where
    it would overwrite or add to an input (``--plot REC/000001/rgb/000000.jpg`` replaced an image)."""
    real = Path(os.path.realpath(path))
    for label, folder in folders:
        if real.is_relative_to(os.path.realpath(folder)):
            raise InputError(f"{where}: inside the {label} {folder}; refusing to write into an input")


def check_folder(where, path):
    """The nearest existing folder above `path` must be a writable directory (probed with a file)."""
    import tempfile

    from .atomic import temp_prefix

    folder = path.parent
    while not folder.exists():
        if folder == folder.parent:
            break
        folder = folder.parent
    if not folder.is_dir():
        raise InputError(f"{where}: cannot write output ({folder} is not a directory)")
    try:
        with tempfile.NamedTemporaryFile(prefix=temp_prefix(path), dir=folder):
            pass
    except OSError as e:
        raise InputError(f"{where}: cannot write output ({one_line(e.strerror or e)})") from None


def _check_suffix(where, path, kind):
    suffix = path.suffix.lower().lstrip(".")
    if kind == "matplotlib":
        from matplotlib.backend_bases import FigureCanvasBase

        known = FigureCanvasBase.get_supported_filetypes()
        if suffix not in known:
            raise InputError(f"{where}: cannot draw a figure as {path.suffix or 'a file without suffix'} "
                             f"(expected one of {', '.join('.' + k for k in sorted(known))})")
    elif kind == "cv2-image":
        import cv2

        if not suffix or not cv2.haveImageWriter(str(path)):
            raise InputError(f"{where}: cannot write an image as {path.suffix or 'a file without suffix'} "
                             f"(expected .png, .jpg, .bmp or .tif)")
