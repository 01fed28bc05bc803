"""Headless rendering of a part with pyrender (EGL; Mesa llvmpipe on the CPU).

Colour, depth and mask of the part at a pose ``T_cam_obj`` seen by an OpenCV camera
(:class:`Renderer`), or of a cell of several meshes under lights fixed in the world
(:class:`SceneRenderer`, for ``tmpl simulate``).  A part that
carries vertex colours or a texture renders in its own colours; a bare CAD part renders in one
matte grey, flat-shaded, so that faces meeting at an edge differ in brightness.  Two directional
lights move with the camera (a head light and a key light from the upper left) so that edges show
whatever the viewpoint.
"""

from __future__ import annotations

import os

import numpy as np

from .camera import gl_pose_from_cv
from .frames import exp_so3, make_T

__all__ = ["Renderer", "SceneRenderer", "Render", "import_pyrender"]

_GREY = (0.72, 0.72, 0.72, 1.0)


def import_pyrender():
    """Import pyrender headless: EGL unless the user chose a platform, numpy 2 shim for np.infty."""
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    if not hasattr(np, "infty"):
        np.infty = np.inf  # pyrender 0.1.45 still refers to the alias numpy 2 removed
    try:
        import pyrender
    except Exception as e:  # PyOpenGL loads the platform's library on import: OSMesa absent, ...
        raise _renderer_error(e) from None
    return pyrender


def _renderer_error(e):
    """The one line for a renderer that cannot start (a platform other than EGL, EGL not installed)."""
    from .errors import InputError, one_line

    platform = os.environ.get("PYOPENGL_PLATFORM", "")
    return InputError(f"cannot start the headless renderer (PYOPENGL_PLATFORM={platform}: {one_line(e, 120)}); "
                      f"tmpl renders with EGL: unset PYOPENGL_PLATFORM or set it to egl, with Mesa's EGL "
                      f"installed (scripts/setup.sh)")


class Render:
    """One rendered view.

    Attributes
    ----------
    colour : ndarray, shape (H, W, 3), uint8
        RGB.
    depth : ndarray, shape (H, W), float32
        Camera-frame z in metres; 0 where the part is absent.
    alpha : ndarray, shape (H, W), float32, or None
        Coverage 0-1 of each pixel by the part (when asked for).  The renderer antialiases (4x
        multisampling): `colour` is premultiplied by it over the black background, so a part
        composited over an image is ``colour + (1 - alpha) * image``.
    """

    __slots__ = ("colour", "depth", "alpha")

    def __init__(self, colour, depth, alpha=None):
        self.colour = colour
        self.depth = depth
        self.alpha = alpha

    @property
    def mask(self):
        """Boolean (H, W): where the part is."""
        return self.depth > 0


class Renderer:
    """Renders one part; create one per process (it holds an OpenGL context).

    Parameters
    ----------
    mesh : trimesh.Trimesh
        The part in metres, object frame.
    uniform_colour : bool or None
        Force the uniform grey (True) or the part's own colours (False); None decides from the mesh.
    """

    def __init__(self, mesh, uniform_colour=None):
        pyrender = import_pyrender()
        self._pr = pyrender
        self.scene = pyrender.Scene(bg_color=[0.0, 0.0, 0.0, 0.0], ambient_light=[0.12, 0.12, 0.12])
        self.scene.add(_pyrender_mesh(pyrender, mesh, uniform_colour))
        self._cam_node = None
        self._head = self.scene.add(pyrender.DirectionalLight(color=np.ones(3), intensity=1.2))
        self._key = self.scene.add(pyrender.DirectionalLight(color=np.ones(3), intensity=1.8))
        # Key light direction in the OpenGL camera frame: from the upper left, 40 degrees off axis.
        self._key_in_cam = make_T(exp_so3(np.deg2rad([30.0, -25.0, 0.0])), np.zeros(3))
        self._renderer = _offscreen(pyrender)

    def render(self, T_cam_obj, camera, alpha=False):
        """Render the part at ``T_cam_obj`` (4, 4) seen by `camera` (its full image); with `alpha`,
        also its coverage (:attr:`Render.alpha`).

        Returns
        -------
        Render
        """
        pr = self._pr
        if self._cam_node is not None:
            self.scene.remove_node(self._cam_node)
        pose_gl = gl_pose_from_cv(T_cam_obj)
        cam = pr.IntrinsicsCamera(camera.fx, camera.fy, camera.cx, camera.cy, znear=0.01, zfar=100.0)
        self._cam_node = self.scene.add(cam, pose=pose_gl)
        self.scene.set_pose(self._head, pose_gl)
        self.scene.set_pose(self._key, pose_gl @ self._key_in_cam)
        self._renderer.viewport_width = camera.width
        self._renderer.viewport_height = camera.height
        flags = pr.RenderFlags.RGBA if alpha else pr.RenderFlags.NONE
        colour, depth = self._renderer.render(self.scene, flags=flags)
        cover = colour[..., 3].astype(np.float32) / 255.0 if alpha else None
        return Render(np.ascontiguousarray(colour[..., :3]), depth, cover)

    def close(self):
        """Release this part's scene; its GPU buffers go with the next render of another scene."""
        self.scene = None
        self._renderer = None


def _pyrender_mesh(pyrender, mesh, uniform_colour=None, colour=_GREY):
    """A pyrender mesh: the part's own colours or texture, else `colour` (RGBA 0-1), matte and
    flat-shaded so that faces meeting at an edge differ in brightness."""
    kind = getattr(mesh.visual, "kind", None)
    own_colours = kind in ("vertex", "texture", "face") if uniform_colour is None else not uniform_colour
    if own_colours:
        return pyrender.Mesh.from_trimesh(mesh, smooth=True)
    material = pyrender.MetallicRoughnessMaterial(baseColorFactor=colour, metallicFactor=0.0, roughnessFactor=1.0)
    return pyrender.Mesh.from_trimesh(mesh, material=material, smooth=False)


class SceneRenderer:
    """Renders a static scene of several meshes under lights fixed in the world (a cell).

    Uses the process's one offscreen renderer (as :class:`Renderer` does), so both may live in one
    process.

    Parameters
    ----------
    ambient : float
        Ambient light level (0-1).
    """

    def __init__(self, ambient=0.15):
        pyrender = import_pyrender()
        self._pr = pyrender
        self.scene = pyrender.Scene(bg_color=[0.0, 0.0, 0.0, 0.0], ambient_light=[ambient] * 3)
        self._nodes = {}
        self._cam_node = None
        self._renderer = _offscreen(pyrender)

    def add_mesh(self, mesh, T_world_obj, label=None, colour=_GREY):
        """Place a mesh (metres, its own frame) at ``T_world_obj`` (4, 4).

        Parameters
        ----------
        label : hashable, optional
            A name to ask for its masks by (:meth:`render_masks`).
        colour : tuple of 4 float
            RGBA 0-1 for a mesh without colours or texture of its own.
        """
        node = self.scene.add(_pyrender_mesh(self._pr, mesh, colour=colour), pose=np.asarray(T_world_obj, float))
        if label is not None:
            self._nodes[label] = node
        return node

    def add_light(self, T_world_light, intensity=3.0, kind="directional", colour=(1.0, 1.0, 1.0)):
        """A light at ``T_world_light`` (OpenGL convention: directional lights shine along -z)."""
        cls = {"directional": self._pr.DirectionalLight, "point": self._pr.PointLight}[kind]
        return self.scene.add(cls(color=np.asarray(colour), intensity=intensity), pose=np.asarray(T_world_light, float))

    def _set_camera(self, T_cam_world, camera):
        if self._cam_node is not None:
            self.scene.remove_node(self._cam_node)
        cam = self._pr.IntrinsicsCamera(camera.fx, camera.fy, camera.cx, camera.cy, znear=0.01, zfar=100.0)
        self._cam_node = self.scene.add(cam, pose=gl_pose_from_cv(T_cam_world))
        self._renderer.viewport_width = camera.width
        self._renderer.viewport_height = camera.height

    def render(self, T_cam_world, camera):
        """Colour and depth of the whole scene seen from ``T_cam_world`` (4, 4) by `camera`.

        Returns
        -------
        Render
            Depth is 0 where nothing was hit.
        """
        self._set_camera(T_cam_world, camera)
        colour, depth = self._renderer.render(self.scene)
        return Render(np.ascontiguousarray(colour[..., :3]), depth)

    def render_masks(self, T_cam_world, camera, label, scene_depth):
        """The full (unoccluded) and the visible mask of the mesh named `label`.

        Parameters
        ----------
        scene_depth : ndarray, shape (H, W)
            The depth of :meth:`render` from the same camera.

        Returns
        -------
        full, visible : ndarray of bool, shape (H, W)
            Visible: not occluded by another mesh more than 2 mm (+0.5 % of the depth) in front.
        """
        self._set_camera(T_cam_world, camera)
        _, depth = self._renderer.render(self.scene, self._pr.RenderFlags.SEG,
                                         seg_node_map={self._nodes[label]: (255, 255, 255)})
        full = depth > 0
        # The segmentation pass's depth differs from the shaded pass's by up to ~0.5 mm (another
        # shader): a pixel is occluded when something lies more than 2 mm (+0.5 %) in front.
        visible = full & (scene_depth >= depth - (0.002 + 0.005 * depth))
        return full, visible


_OFFSCREEN = []


def _offscreen(pyrender):
    """The process's one offscreen renderer, created on first use and kept until exit.

    pyrender's ``OffscreenRenderer.delete`` terminates the EGL display, which breaks every other
    context of the process; so a process keeps one renderer and resizes its viewport per call.
    """
    if not _OFFSCREEN:
        try:
            _OFFSCREEN.append(pyrender.OffscreenRenderer(64, 64))
        except Exception as e:  # an unsupported platform (glx without a display), no EGL device
            raise _renderer_error(e) from None
    return _OFFSCREEN[0]
