"""Shared fixtures: a small self-made part (a few hundred faces), paths to ../shared/data."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

ROOT = Path(__file__).resolve().parent.parent
SHARED_DATA = ROOT.parent / "shared" / "data"


def make_fixture_part():
    """A 60 x 40 x 25 mm block with a through hole and a corner notch (trimesh + manifold3d)."""
    import trimesh

    block = trimesh.creation.box(extents=[60, 40, 25])
    hole = trimesh.creation.cylinder(radius=8, height=40, sections=24)
    hole.apply_translation([-12, 0, 0])
    notch = trimesh.creation.box(extents=[20, 20, 40])
    notch.apply_translation([30, 20, 0])
    return trimesh.boolean.difference([block, hole, notch], engine="manifold")


@pytest.fixture(scope="session")
def part_stl(tmp_path_factory):
    """Path of the fixture part as a binary STL in millimetres."""
    path = tmp_path_factory.mktemp("cad") / "block.stl"
    make_fixture_part().export(path)
    return path


@pytest.fixture(scope="session")
def small_config():
    """A quick training configuration: level-1 upper hemisphere, one distance, three in-plane angles."""
    from tmpl.train import TrainConfig

    return TrainConfig(level=1, distances=(0.30,), inplane_step_deg=20.0, inplane_range_deg=20.0)


@pytest.fixture(scope="session")
def trained(part_stl, small_config, tmp_path_factory):
    """The fixture part trained with `small_config` on one worker, written to disk."""
    from tmpl.train import train

    out = tmp_path_factory.mktemp("db") / "block.h5"
    return train(part_stl, small_config, out, workers=1)


def shared_data(*parts):
    """Path under ../shared/data, or skip the test with a clear reason when it is absent."""
    p = SHARED_DATA.joinpath(*parts)
    if not p.exists():
        pytest.skip(f"real data not available: {p} is absent")
    return p


@pytest.fixture
def rng():
    return np.random.default_rng(12345)
