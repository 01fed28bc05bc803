"""The paper's Table II and Figures 6-7 from a run's estimates and the true pose.

Errors are ``estimate - truth`` for position (base frame, m) and ``log(R_est @ R_true^T)`` for
orientation (rad, base frame: the left-perturbation error, CONVENTIONS.md).  Over the last half of
the run: the std of each estimate's error per axis, and the fused estimate's mean absolute error per
axis.

For a symmetric part a pose equivalent to the truth under one of its symmetries is right: given the
part's symmetry transformations ``S`` (``T_obj_obj``, identity first; BOP's
:func:`tmpl.dataset.metrics.symmetry_transforms`), every error is taken against the equivalent true
pose ``T_true @ S_i`` nearest to the estimate (:func:`nearest_equivalent`).
"""

from __future__ import annotations

import numpy as np

from ..frames import log_so3, quat_to_matrix

__all__ = ["errors", "nees", "table_ii", "format_table_ii", "plot_run", "nearest_equivalent", "NEES_MEDIAN"]

# Medians of chi-square with 6 and 3 degrees of freedom: a consistent estimate's NEES medians (6-dof, 3-dof)
NEES_MEDIAN = (5.35, 2.37)

AXES = ("x", "y", "z", "v0", "v1", "v2")


def nearest_equivalent(R_est, T_true, S=None):
    """The true pose equivalent under the part's symmetries that is nearest to an estimate.

    Parameters
    ----------
    R_est : ndarray, shape (3, 3)
        The estimated rotation (``R_a_obj``, any frame a).
    T_true : ndarray, shape (4, 4)
        The true ``T_a_obj``.
    S : ndarray, shape (n, 4, 4), optional
        The part's symmetry transformations ``T_obj_obj``; None: the identity alone.

    Returns
    -------
    ndarray, shape (4, 4)
        ``T_true @ S_i`` with the least rotation angle to `R_est` (the first such: the identity on a tie).
    """
    if S is None or len(S) <= 1:
        return np.asarray(T_true, float)
    R = np.einsum("ij,njk->nik", T_true[:3, :3], S[:, :3, :3])
    cos = (np.einsum("ij,nij->n", R_est, R) - 1.0) / 2.0      # cos of the angle of R_est^T R_i
    return T_true @ S[int(np.argmax(cos))]


def errors(estimates, key, T_true, S=None):
    """(K, 6) errors of one estimate stream (NaN where not initialised).

    Parameters
    ----------
    estimates : list of StepEstimate
    key : {'base', 'hand', 'fused'}
    T_true : ndarray, shape (4, 4) or (K, 4, 4)
    S : ndarray, shape (n, 4, 4), optional
        The part's symmetries: errors against the nearest equivalent true pose.
    """
    T_true = np.broadcast_to(T_true, (len(estimates), 4, 4))
    out = np.full((len(estimates), 6), np.nan)
    for i, (s, T) in enumerate(zip(estimates, T_true)):
        e = getattr(s, key)
        if e is not None:
            R = quat_to_matrix(e.q)
            T = nearest_equivalent(R, T, S)
            out[i, :3] = e.t - T[:3, 3]
            out[i, 3:] = log_so3(R @ T[:3, :3].T)
    return out


def nees(estimates, key, T_true, S=None):
    """(K, 2) normalised estimation error squared of one estimate stream against the truth.

    Per step, the position's ``e_t^T P_t^-1 e_t`` (3 dof) and the orientation's ``e_v^T P_v^-1 e_v``
    (3 dof), with the errors of :func:`errors` (``P_v`` is the left perturbation's covariance in
    the base frame, the frame of ``e_v``); their sum is the 6-dof NEES of the block-diagonal pose
    covariance the estimates carry (they keep no cross-covariance).  A consistent estimate's NEES
    follows chi-square: medians :data:`NEES_MEDIAN` (5.35 for 6 dof, 2.37 for 3), means 6 and 3;
    an overconfident one (covariance too small by a factor f) lies f times higher.

    Parameters
    ----------
    estimates, key, T_true, S :
        As :func:`errors` (the estimates' ``P_t`` (m^2) and ``P_v`` (rad^2) in the base frame).

    Returns
    -------
    ndarray, shape (K, 2)
        Position and orientation NEES; NaN where the estimate does not exist.
    """
    e = errors(estimates, key, T_true, S)
    out = np.full((len(estimates), 2), np.nan)
    for i, s in enumerate(estimates):
        est = getattr(s, key)
        if est is not None and np.isfinite(e[i]).all():
            out[i, 0] = e[i, :3] @ np.linalg.solve(est.P_t, e[i, :3])
            out[i, 1] = e[i, 3:] @ np.linalg.solve(est.P_v, e[i, 3:])
    return out


def table_ii(estimates, T_true, S=None):
    """Std of estimates I, II and fused, and the fused mean absolute error, per axis.

    Returns
    -------
    table : dict
        ``'std_base' | 'std_hand' | 'std_fused' | 'mean_err_fused' -> (6,)`` over x, y, z (m) and
        v0, v1, v2 (rad), computed over the last half of the steps (NaN for an estimate that
        never existed there).
    """
    half = len(estimates) // 2
    out = {}
    for key in ("base", "hand", "fused"):
        e = errors(estimates, key, T_true)[half:]
        out[f"std_{key}"] = _nan_stat(np.nanstd, e)
        if key == "fused":
            out["mean_err_fused"] = _nan_stat(np.nanmean, np.abs(e))
    return out


def _nan_stat(fn, e):
    """``fn(e, axis=0)`` over the finite entries; NaN (and no warning) for a column without any,
    as when an estimator never initialised."""
    out = np.full(e.shape[1], np.nan)
    ok = np.isfinite(e).any(axis=0)
    if ok.any():
        out[ok] = fn(e[:, ok], axis=0)
    return out


def format_table_ii(table):
    """Table II as text."""
    rows = [("std estimate I (base)", "std_base"), ("std estimate II (hand)", "std_hand"),
            ("std fused", "std_fused"), ("mean |error| fused", "mean_err_fused")]
    lines = [f"{'':<24}" + "".join(f"{a:>9}" for a in AXES) + "    (x, y, z in m; v in rad; last half)"]
    for label, key in rows:
        lines.append(f"{label:<24}" + "".join(f"{v:>9.4f}" for v in table[key]))
    return "\n".join(lines)


def plot_run(estimates, T_true, path):
    """Figures 6 and 7: position and quaternion components over time (I, II, fused, truth)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..frames import quat_canonical, quat_from_matrix

    k = np.array([s.stamp for s in estimates])
    T_true = np.broadcast_to(T_true, (len(estimates), 4, 4))
    q_true = quat_canonical(quat_from_matrix(T_true[:, :3, :3]))
    fig, axes = plt.subplots(2, 4, figsize=(16, 7))
    styles = {"base": ("estimate I (base)", "tab:blue"), "hand": ("estimate II (hand)", "tab:orange"),
              "fused": ("fused", "tab:green")}
    for key, (label, col) in styles.items():
        t = np.array([s_.t if s_ is not None else [np.nan] * 3 for s_ in (getattr(s, key) for s in estimates)])
        q = np.array([_near(s_.q, qt) if s_ is not None else [np.nan] * 4
                      for s_, qt in zip((getattr(s, key) for s in estimates), q_true)])
        for i in range(3):
            axes[0, i].plot(k, t[:, i], color=col, lw=1, label=label)
        for i in range(4):
            axes[1, i].plot(k, q[:, i], color=col, lw=1, label=label)
    for i, name in enumerate("xyz"):
        axes[0, i].plot(k, T_true[:, i, 3], "k--", lw=1, label="truth")
        axes[0, i].set_title(f"position {name} (m)")
    for i, name in enumerate("wxyz"):
        axes[1, i].plot(k, q_true[:, i], "k--", lw=1, label="truth")
        axes[1, i].set_title(f"quaternion {name}")
    axes[0, 3].axis("off")
    axes[0, 0].legend(loc="best", fontsize=8)
    for ax in axes.ravel():
        ax.set_xlabel("time (s)")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _near(q, ref):
    """The sign of q closest to ref, so plotted components do not jump between q and -q."""
    return q if q @ ref >= 0 else -q
