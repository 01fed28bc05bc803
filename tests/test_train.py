import cv2
import numpy as np
import pytest

from tmpl.frames import make_T
from tmpl.train import train


def test_counts_and_indices(trained, small_config):
    db = trained.db
    # level 1 upper hemisphere: 25 viewpoints; one distance; in-plane -20, 0, 20.
    assert trained.n_views == 25 * 1 * 3
    assert len(db) + trained.n_dropped == trained.n_views
    assert len(db) >= 0.9 * trained.n_views
    assert set(np.unique(db.inplane_index)) <= {0, 1, 2}
    np.testing.assert_allclose(db.distance_m, 0.30)
    assert trained.spacing_deg == pytest.approx(31.7, abs=0.1)


def test_poses_are_orthonormal_and_look_at_the_centre(trained):
    db = trained.db
    R = db.R_cam_obj
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)
    centre_cam = (R @ db.model_centre) + db.t_cam_obj
    np.testing.assert_allclose(centre_cam[:, :2], 0.0, atol=1e-12)
    np.testing.assert_allclose(centre_cam[:, 2], db.distance_m, atol=1e-12)


def test_features_project_onto_their_own_silhouette(trained, part_stl):
    from tmpl.cad import load_part
    from tmpl.render import Renderer

    db = trained.db
    renderer = Renderer(load_part(part_stl).mesh)
    for i in range(0, len(db), 7):
        r = renderer.render(make_T(db.R_cam_obj[i], db.t_cam_obj[i]), db.camera)
        ys, xs = np.nonzero(r.mask)
        np.testing.assert_array_equal(db.bbox[i], [xs.min(), ys.min(), np.ptp(xs) + 1, np.ptp(ys) + 1])
        for level, grow in ((0, 1), (1, 3)):
            f = db.features[level][i].astype(int)
            assert len(f) >= 16 >> level
            x = ((db.bbox[i, 0] >> level) + f[:, 0]) << level
            y = ((db.bbox[i, 1] >> level) + f[:, 1]) << level
            region = cv2.dilate(r.mask.astype(np.uint8), np.ones((2 * grow + 1,) * 2, np.uint8)) > 0
            assert region[y, x].all(), f"template {i} level {level}: features off the silhouette"
            assert np.all((f[:, 2] >= 0) & (f[:, 2] < 8))


def test_parallel_equals_serial(part_stl, small_config, trained):
    par = train(part_stl, small_config, output=None, workers=2).db
    ser = trained.db
    assert len(par) == len(ser)
    np.testing.assert_array_equal(par.bbox, ser.bbox)
    np.testing.assert_array_equal(par.R_cam_obj, ser.R_cam_obj)
    for level in range(ser.pyramid_levels):
        for a, b in zip(par.features[level], ser.features[level]):
            np.testing.assert_array_equal(a, b)


def test_coloured_mesh_renders_in_its_own_colours(part_stl):
    import trimesh

    from tmpl.render import Renderer
    from tmpl.viewsphere import look_at_pose

    mesh = trimesh.load(part_stl, force="mesh")
    mesh.apply_scale(1e-3)
    mesh.visual.vertex_colors = np.tile([200, 30, 30, 255], (len(mesh.vertices), 1)).astype(np.uint8)
    from tmpl.camera import DEFAULT_CAMERA

    R, t = look_at_pose([0.2, 0.3, 0.9], 0.3, 0.0, mesh.bounding_box.centroid)
    r = Renderer(mesh).render(make_T(R, t), DEFAULT_CAMERA)
    rgb = r.colour[r.mask].astype(float).mean(0)
    assert rgb[0] > 2 * rgb[1] and rgb[0] > 2 * rgb[2]  # red part stays red
    grey = Renderer(mesh, uniform_colour=True).render(make_T(R, t), DEFAULT_CAMERA)
    g = grey.colour[grey.mask].astype(float).mean(0)
    assert np.ptp(g) < 3  # uniform grey


def test_units_convert_and_implausible_size_warns(part_stl):
    from tmpl.cad import load_part

    mm = load_part(part_stl, "mm")
    np.testing.assert_allclose(mm.mesh.extents, [0.060, 0.040, 0.025], atol=1e-9)
    with pytest.warns(UserWarning, match=r"60000\.0 mm across .* --units"):
        load_part(part_stl, "m")
    with pytest.raises(ValueError, match="--units"):
        load_part(part_stl, "inch")
