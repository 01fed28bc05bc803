import h5py
import numpy as np
import pytest

from tmpl.errors import InputError
from tmpl.templates import FORMAT_VERSION, load_db, save_db


def test_round_trip_keeps_everything(trained, tmp_path):
    db = trained.db
    back = load_db(trained.path)
    assert back.name == db.name == "block"
    assert back.camera == db.camera
    for key in ("R_cam_obj", "t_cam_obj", "bbox", "centre_px", "viewpoint_index", "distance_index",
                "inplane_index", "distance_m", "model_vertices", "model_centre", "model_surface"):
        np.testing.assert_array_equal(getattr(back, key), getattr(db, key), err_msg=key)
    assert back.pyramid_levels == db.pyramid_levels == 2
    for level in range(2):
        assert len(back.features[level]) == len(db)
        for a, b in zip(back.features[level], db.features[level]):
            np.testing.assert_array_equal(a, b)
    assert back.meta["model_sha256"] == db.meta["model_sha256"] and len(db.meta["model_sha256"]) == 64
    assert back.meta["sampling"]["distances_m"] == [0.30]
    assert back.meta["features"]["num_features"] == 63
    assert back.diameter == pytest.approx(db.diameter)
    assert back.meta["contour"]["n_points"] == 128
    for a, b in zip(back.contour_points + back.contour_normals, db.contour_points + db.contour_normals):
        np.testing.assert_array_equal(a, b)
    for a, b in zip(back.contour_polar, db.contour_polar):
        assert a.dtype == bool
        np.testing.assert_array_equal(a, b)
    assert any(p.any() for p in db.contour_polar) and not all(p.all() for p in db.contour_polar)
    # Re-saving the loaded database gives the same content.
    again = load_db(save_db(back, tmp_path / "again.h5"))
    np.testing.assert_array_equal(again.bbox, db.bbox)


def test_provenance_attributes(trained):
    with h5py.File(trained.path) as f:
        assert f.attrs["format"] == FORMAT_VERSION
        assert f.attrs["units_stored"] == "m"
        assert "T_a_b maps points from frame b into frame a" in f.attrs["frame_convention"]
        assert f.attrs["model_units"] == "mm"
        assert f.attrs["n_templates"] == len(trained.db)


def test_unknown_format_version_is_refused(trained, tmp_path):
    path = tmp_path / "future.h5"
    save_db(trained.db, path)
    with h5py.File(path, "a") as f:
        f.attrs["format"] = FORMAT_VERSION + 1
    with pytest.raises(InputError, match=f"unknown database format version {FORMAT_VERSION + 1}"):
        load_db(path)


def test_not_a_database(tmp_path):
    txt = tmp_path / "x.h5"
    txt.write_text("hello")
    with pytest.raises(InputError, match="not an HDF5 file"):
        load_db(txt)
    other = tmp_path / "other.h5"
    with h5py.File(other, "w") as f:
        f["a"] = 1
    with pytest.raises(InputError, match="not a tmpl template database"):
        load_db(other)
    with pytest.raises(InputError, match="not found"):
        load_db(tmp_path / "missing.h5")


def test_failed_write_leaves_nothing(trained, tmp_path, monkeypatch):
    import tmpl.templates as T

    def boom(f, db):
        f.attrs["format"] = 1
        raise KeyboardInterrupt  # an interrupted run, half-way through writing

    monkeypatch.setattr(T, "_write", boom)
    target = tmp_path / "db.h5"
    with pytest.raises(KeyboardInterrupt):
        save_db(trained.db, target)
    assert list(tmp_path.iterdir()) == []


def test_failed_write_keeps_the_previous_database(trained, tmp_path, monkeypatch):
    import tmpl.templates as T

    target = save_db(trained.db, tmp_path / "db.h5")
    before = target.read_bytes()
    monkeypatch.setattr(T, "_write", lambda f, db: (_ for _ in ()).throw(RuntimeError("disk full")))
    with pytest.raises(RuntimeError):
        save_db(trained.db, target)
    assert target.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["db.h5"]


def test_format_1_database_still_loads_without_contour_models(trained, tmp_path):
    path = save_db(trained.db, tmp_path / "v1.h5")
    with h5py.File(path, "a") as f:  # what tmpl wrote before contour models
        f.attrs["format"] = 1
        del f.attrs["contour"]
        del f["contours"]
    old = load_db(path)
    assert old.meta["format"] == 1 and old.contour_points is None and len(old) == len(trained.db)
    with h5py.File(save_db(old, tmp_path / "again.h5")) as f:  # re-saved as what it is
        assert f.attrs["format"] == 1 and "contours" not in f


def test_contour_models_lie_on_the_part_with_unit_normals(trained):
    db = trained.db
    assert len(db.contour_points) == len(db)
    counts = np.array([len(p) for p in db.contour_points])
    assert counts.min() >= 32 and counts.max() <= 128 + 64  # silhouette and interior points (ContourParams)
    half = np.abs(db.model_vertices).max(0)  # the block is centred: |p| within its half extents
    for p, n in zip(db.contour_points, db.contour_normals):
        assert np.all(np.abs(p) <= half + 0.002)
        np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-5)


def test_format_2_database_loads_polarity_free_and_a_damaged_polarity_is_refused(trained, tmp_path):
    """What tmpl wrote before format 3 (no /contours/polar) loads with no polarity flags, its
    model refined polarity-free, and is re-saved as format 2; a flag other than 0 or 1 is one
    line naming the dataset."""
    from tmpl.refine import ContourModel

    path = save_db(trained.db, tmp_path / "v2.h5")
    with h5py.File(path, "a") as f:
        f.attrs["format"] = 2
        del f["contours/polar"]
    old = load_db(path)
    assert old.meta["format"] == 2 and old.contour_polar is None and old.contour_points is not None
    assert not ContourModel.from_db(old).polar.any()
    with h5py.File(save_db(old, tmp_path / "again.h5")) as f:
        assert f.attrs["format"] == 2 and "polar" not in f["contours"]
    bad = save_db(trained.db, tmp_path / "bad.h5")
    with h5py.File(bad, "a") as f:
        f["contours/polar"][0] = 2
    with pytest.raises(InputError, match="contours/polar holds values other than 0 and 1"):
        load_db(bad)
