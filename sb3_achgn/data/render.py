"""Rendered frames of the seven systems: a fixed side view, square RGB uint8, cheap enough to render every step.

The camera looks along +y at the plane y = 0 in which every chain moves, x to the right and z up, with the pivot
(or the cart's rail) at the centre. Its distance makes the view's half-height (and half-width) ``extent`` metres in
that plane, so :func:`world_to_pixel` is a plain affine map. The renderer keeps a copy of the system's MJCF model with
cheap settings (no shadows, reflections, skybox or backdrop: the links are orange on black) and with the moving
geoms thickened to at least :data:`MIN_WIDTH_PIXELS` pixels, so thin links do not vanish at small sizes; the copy
is only posed (``mj_kinematics``), never stepped, and its inertias are not taken from the geoms
(``inertiafromgeom="false"``), so the thickening is visual only. See docs/environments.md, "Rendered frames".
"""

from __future__ import annotations

import math
import os
from types import TracebackType
from typing import Any

import mujoco
import numpy as np
from tqdm.auto import tqdm

from sb3_achgn.envs import ASSETS, get_physics_spec
from sb3_achgn.envs.rewards import CART_MARGIN

FRAME_SIZE = 64
"""Default side of the square frames in pixels."""

MIN_WIDTH_PIXELS = 1.5
"""The thinnest a link, or the cart's height, may be drawn, in pixels: a thinner capsule falls between pixel
centres and flickers in and out of the frame as it turns."""

VIEW_MARGIN = 0.25
"""Metres of view beyond the chain's reach (and the cart's range): room for the thickened tip."""

_RENDERING_OFF = (
    mujoco.mjtRndFlag.mjRND_SHADOW,
    mujoco.mjtRndFlag.mjRND_REFLECTION,
    mujoco.mjtRndFlag.mjRND_SKYBOX,
)
_BACKDROP_GROUP = 0  # the checkered plane of common.xml; the links, cart and rail are in group 1
_RENDER_BLOCK = 1024  # frames per progress-bar update


def _gl_context(size: int) -> Any:
    """An offscreen OpenGL context of the backend ``MUJOCO_GL`` names now (``egl`` where sb3_achgn.envs found no
    display), as Gymnasium's renderer picks it. ``mujoco.Renderer`` picks its backend when mujoco is first imported,
    which may be before sb3_achgn.envs set the variable: it then tries GLFW and fails without a display."""
    backend = os.environ.get("MUJOCO_GL", "glfw").lower()
    if backend == "egl":
        from mujoco.egl import GLContext
    elif backend == "osmesa":
        from mujoco.osmesa import GLContext
    else:
        from mujoco.glfw import GLContext
    return GLContext(size, size)


def default_extent(system: str) -> float:
    """Half-height in metres of the default view of ``system``: the chain's reach, each link 1 m, plus
    :data:`VIEW_MARGIN`, plus the reward's centring margin (2 m: the track on which the task cares where the cart
    is, and the half-width of :func:`~sb3_achgn.data.sample_initial_states`' cart positions) where a cart slides; a
    cart driven further leaves the frame."""
    spec = get_physics_spec(system)
    return len(spec.link_coordinates) + VIEW_MARGIN + (CART_MARGIN if spec.has_cart else 0.0)


def checked_view(system: str, size: int, extent: float | None) -> tuple[str, int, float]:
    """``(system's short name, size, extent)`` with the default extent filled in, or a ValueError."""
    spec = get_physics_spec(system)
    if isinstance(size, bool) or not isinstance(size, int | np.integer) or size < 8:
        raise ValueError(f"frame size must be an integer number of pixels >= 8, got {size!r}")
    extent = default_extent(spec.name) if extent is None else float(extent)
    if not (math.isfinite(extent) and extent > 0):
        raise ValueError(f"extent must be a positive distance in m (the view's half-height), got {extent}")
    return spec.name, int(size), extent


def world_to_pixel(
    system: str, x: float | np.ndarray, z: float | np.ndarray, size: int = FRAME_SIZE, extent: float | None = None
) -> tuple[float | np.ndarray, float | np.ndarray]:
    """``(row, col)`` in pixels of the point ``(x, 0, z)`` in :class:`FrameRenderer`'s frames of ``system``.

    Pixel ``(i, j)`` covers rows [i - 0.5, i + 0.5) around its centre; row 0 is the top. The view spans
    [-extent, extent] in both x and z, so e.g. the pivot (0, 0) is at ``((size - 1) / 2, (size - 1) / 2)``.
    """
    _, size, extent = checked_view(system, size, extent)
    half = size / 2
    # (x, z) in [-extent, extent] -> image coordinates in [0, size] from the top-left corner -> pixel centres
    return half * (1.0 - np.asarray(z) / extent) - 0.5, half * (1.0 + np.asarray(x) / extent) - 0.5


def _thicken(model: mujoco.MjModel, radius: float) -> None:
    """Widen the links (capsules, spheres) to at least ``radius`` and the cart (box) to at least that half-height.

    The cart is also made deeper than the widened links, so it still hides their bases at the pivot as the thin
    rods inside it are hidden in the original. Static geoms (rail, base) stay as they are: they are the same in
    every frame.
    """
    link = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_MATERIAL, "link")
    cart = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_MATERIAL, "cart")
    # numpy's integers do not compare equal to pybind11's enums: compare ints
    round_types = (int(mujoco.mjtGeom.mjGEOM_CAPSULE), int(mujoco.mjtGeom.mjGEOM_SPHERE))
    box = int(mujoco.mjtGeom.mjGEOM_BOX)
    for geom in range(model.ngeom):
        size = model.geom_size[geom]  # a view: writes go to the model
        kind, material = int(model.geom_type[geom]), int(model.geom_matid[geom])
        if material == link and kind in round_types:
            size[0] = max(size[0], radius)
        elif material == cart and kind == box:
            # (half-length along x, half-depth along y, half-height along z)
            size[0], size[2] = max(size[0], radius), max(size[2], radius)
            size[1] = max(size[1], 2.0 * radius)


class FrameRenderer:
    """Renders frames ``(size, size, 3)`` uint8 of one system posed at given generalized coordinates.

    A fixed free camera (azimuth 90, elevation 0, looking at the origin, as the environments' default view) at the
    distance where MuJoCo's vertical field of view (``fovy``, 45 degrees) shows ``extent`` metres above and below
    the origin in the plane y = 0. About 0.5 ms (pendulum) to 2 ms (acro3bot) per 64-pixel frame with Mesa's EGL
    on the CPU (docs/environments.md, "Rendered frames"), and about 0.2 s to create (the OpenGL context it holds:
    close it, or use it as a context manager).

    :param system: short name or Gymnasium id of one of the seven systems.
    :param size: side of the square frames in pixels (at least 8).
    :param extent: half-height of the view in metres (default :func:`default_extent`).
    """

    def __init__(self, system: str, size: int = FRAME_SIZE, extent: float | None = None) -> None:
        name, self.size, self.extent = checked_view(system, size, extent)
        self.spec = get_physics_spec(name)
        model = mujoco.MjModel.from_xml_path(str(ASSETS / self.spec.xml))
        model.vis.quality.shadowsize = 0
        model.vis.global_.offwidth = model.vis.global_.offheight = self.size
        # A pixel is 2 extent / size metres wide; a capsule of radius r is 2 r / pixel pixels wide.
        _thicken(model, MIN_WIDTH_PIXELS / 2 * 2 * self.extent / self.size)
        self.model = model
        self._data = mujoco.MjData(model)
        self._camera = mujoco.MjvCamera()
        self._camera.type = mujoco.mjtCamera.mjCAMERA_FREE
        self._camera.azimuth, self._camera.elevation = 90.0, 0.0
        self._camera.lookat[:] = 0.0
        self._camera.distance = self.extent / math.tan(math.radians(model.vis.global_.fovy / 2))
        self._option = mujoco.MjvOption()
        self._option.geomgroup[_BACKDROP_GROUP] = 0
        self._perturb = mujoco.MjvPerturb()
        self._scene = mujoco.MjvScene(model, maxgeom=model.ngeom)  # the model's geoms, no decorations
        self._viewport = mujoco.MjrRect(0, 0, self.size, self.size)
        self._pixels = np.empty((self.size, self.size, 3), dtype=np.uint8)  # bottom row first, as OpenGL reads
        self._gl = _gl_context(self.size)
        self._gl.make_current()
        self._context: mujoco.MjrContext | None = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_100)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._context)

    def render(self, qpos: np.ndarray) -> np.ndarray:
        """Frames ``(N, size, size, 3)`` uint8 of the poses ``qpos (N, nq)`` (generalized coordinates, qpos order)."""
        qpos = np.asarray(qpos, dtype=np.float64)
        nq = self.model.nq
        if qpos.ndim != 2 or qpos.shape[1] != nq:
            raise ValueError(
                f"{self.spec.name} poses must be qpos of shape (N, {nq}) {self.spec.coordinate_names}, got {qpos.shape}"
            )
        if not np.all(np.isfinite(qpos)):
            raise ValueError(f"{self.spec.name} poses contain NaN or inf; there is nothing to draw")
        frames = np.empty((len(qpos), self.size, self.size, 3), dtype=np.uint8)
        if self._context is None:
            raise RuntimeError("this FrameRenderer is closed")
        self._gl.make_current()  # another renderer's context may have been made current since
        model, data, scene = self.model, self._data, self._scene
        for i, pose in enumerate(qpos):
            data.qpos[:] = pose
            # Poses only: kinematics places the bodies and geoms, camlight the (world-fixed) light.
            mujoco.mj_kinematics(model, data)
            mujoco.mj_camlight(model, data)
            mujoco.mjv_updateScene(
                model, data, self._option, self._perturb, self._camera, mujoco.mjtCatBit.mjCAT_ALL, scene
            )
            for flag in _RENDERING_OFF:  # mjv_updateScene resets the scene's flags to the model's
                scene.flags[flag] = 0
            mujoco.mjr_render(self._viewport, scene, self._context)
            mujoco.mjr_readPixels(self._pixels, None, self._viewport, self._context)
            frames[i] = self._pixels[::-1]  # (size, size, 3), bottom-up -> top row first
        return frames

    def close(self) -> None:
        """Free the OpenGL context; closing twice is harmless."""
        if self._context is not None:
            self._gl.make_current()
            self._context.free()
            self._context = None
            self._gl.free()

    def __enter__(self) -> FrameRenderer:
        return self

    def __exit__(
        self, kind: type[BaseException] | None, error: BaseException | None, traceback: TracebackType | None
    ) -> None:
        self.close()


def render_frames(
    system: str, qpos: np.ndarray, size: int = FRAME_SIZE, extent: float | None = None, progress: bool = False
) -> np.ndarray:
    """Frames ``(..., size, size, 3)`` uint8 of the poses ``qpos (..., nq)``, by one :class:`FrameRenderer`."""
    spec = get_physics_spec(system)
    qpos = np.asarray(qpos, dtype=np.float64)
    if qpos.ndim < 1 or qpos.shape[-1] != spec.n:
        raise ValueError(f"{spec.name} poses must be qpos of shape (..., {spec.n}), got {qpos.shape}")
    flat = qpos.reshape(-1, spec.n)  # (..., nq) -> (M, nq)
    with FrameRenderer(spec.name, size, extent) as renderer:
        frames = np.empty((len(flat), renderer.size, renderer.size, 3), dtype=np.uint8)
        with tqdm(total=len(flat), desc=f"{spec.name}: frames", disable=not progress, leave=False) as bar:
            for start in range(0, len(flat), _RENDER_BLOCK):
                stop = min(start + _RENDER_BLOCK, len(flat))
                frames[start:stop] = renderer.render(flat[start:stop])
                bar.update(stop - start)
    return frames.reshape(*qpos.shape[:-1], *frames.shape[1:])
