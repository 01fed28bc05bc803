"""Session 12's speed work on the detector's kernels (issue 10): each rewritten kernel or helper
gives the values of a reference written here, from the definition, bit for bit."""

from __future__ import annotations

import math

import numpy as np

import tmpl.refine as RF
from tests.test_kernel_equivalence import ref_grad_at  # the bilinear gradient as first written


def _samples_along():
    from numba import njit

    @njit
    def run(gx, gy, u, v, nu, nv, search, sx, sy, inside):
        for k in range(len(u)):
            RF._samples_along(gx, gy, u[k], v[k], nu[k], nv[k], search, sx[k], sy[k], inside[k])

    return run


def test_samples_along_a_normal_equal_the_bilinear_definition():
    """The moving-edge search's samples (the bounds and the point hoisted out of the loop) are the
    bilinear gradients of the definition at ``(u, v) + i (nu, nv)``: inside, across and past
    every border, at the last pixel the bilinear reads (``w - 1.001``), NaN places, every search
    width."""
    rng = np.random.default_rng(120)
    gx = rng.integers(-300, 300, (23, 31)).astype(np.float32)
    gy = rng.integers(-300, 300, (23, 31)).astype(np.float32)
    h, w = gx.shape
    n = 400
    u = rng.uniform(-3, w + 2, n)
    v = rng.uniform(-3, h + 2, n)
    a = rng.uniform(0, 2 * math.pi, n)
    nu, nv = np.cos(a), np.sin(a)
    u[:4], v[:4], nu[:4], nv[:4] = w - 1.001, h - 1.001, 1.0, 0.0  # the last readable place, axis-aligned
    u[4], v[5], nu[6] = math.nan, math.nan, math.nan
    u[7:9], v[7:9], nu[7:9], nv[7:9] = (w - 1.0005, 5.0), (5.0, h - 1.0005), (0.0, 1.0), (1.0, 0.0)  # just past it
    run = _samples_along()
    inside_seen = outside_seen = 0
    for search in (0, 1, 2, 8):
        ns = 2 * search + 1
        sx, sy, inside = np.empty((n, ns)), np.empty((n, ns)), np.empty((n, ns), np.bool_)
        run(gx, gy, u, v, nu, nv, search, sx, sy, inside)
        for k in range(n):
            for j in range(ns):
                i = j - search
                want = ref_grad_at(gx, gy, u[k] + i * nu[k], v[k] + i * nv[k])
                assert (sx[k, j], sy[k, j], bool(inside[k, j])) == want, (search, k, j)
        inside_seen += inside.sum()
        outside_seen += (~inside).sum()
    assert inside_seen > 1000 and outside_seen > 1000
