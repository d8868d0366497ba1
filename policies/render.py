"""Rendering a task's MuJoCo twin for gymnasium: ``render_mode="rgb_array"`` frames and ``"human"`` windows.

Frames come from MuJoCo's own renderer (``mujoco.Renderer``). Without a display, MuJoCo must draw
through EGL: importing tether sets ``MUJOCO_GL=egl`` when neither ``DISPLAY`` nor ``WAYLAND_DISPLAY``
is set and the variable is unset (MuJoCo reads it once, when it is first imported). The twin keeps
collision geometry only (visual meshes are discarded), so a frame shows what the physics and the
safety layer see; the task's target is drawn as a green sphere.
"""

from __future__ import annotations

import os
from typing import Any

import mujoco
import numpy as np

RENDER_MODES = ("rgb_array", "human")
#: frame size of ``rgb_array`` (pixels); within MuJoCo's default offscreen buffer (640 x 480)
FRAME_WIDTH, FRAME_HEIGHT = 480, 360
TARGET_RADIUS_M = 0.03


class RenderError(ValueError):
    """A render mode that cannot work here (unknown, or ``human`` without a display)."""


def has_display() -> bool:
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def available_render_modes() -> list[str]:
    """The modes that work here: ``human`` only with a display (gymnasium's checker tries each one)."""
    return ["rgb_array", "human"] if has_display() else ["rgb_array"]


def check_render_mode(render_mode: str | None) -> str | None:
    if render_mode is None:
        return None
    if render_mode not in RENDER_MODES:
        raise RenderError(f"unknown render_mode {render_mode!r} (choose from {', '.join(RENDER_MODES)})")
    if render_mode == "human" and not has_display():
        raise RenderError("render_mode 'human' needs a display (DISPLAY or WAYLAND_DISPLAY); use 'rgb_array' "
                          "headless, e.g. with gymnasium's RecordVideo")
    return render_mode


class TwinRenderer:
    """Draws a twin (its MjModel/MjData) from a free camera framing the whole robot."""

    def __init__(self, render_mode: str, width: int = FRAME_WIDTH, height: int = FRAME_HEIGHT) -> None:
        self.render_mode = check_render_mode(render_mode)
        self.width, self.height = width, height
        self._model: mujoco.MjModel | None = None
        self._renderer: mujoco.Renderer | None = None
        self._viewer: Any = None
        self.camera = mujoco.MjvCamera()

    def _bind(self, model: mujoco.MjModel) -> None:
        """(Re)build for ``model``: a task rebuilds its twin when the domain randomisation changes it."""
        if model is self._model:
            return
        self.close()
        self._model = model
        mujoco.mjv_defaultFreeCamera(model, self.camera)
        self.camera.azimuth, self.camera.elevation = 135.0, -20.0
        self.camera.distance *= 0.7  # the default frames the bounding sphere loosely
        if self.render_mode == "rgb_array":
            try:
                self._renderer = mujoco.Renderer(model, self.height, self.width)
            except Exception as exc:  # MuJoCo raises whatever its GL backend raises
                raise RenderError(f"MuJoCo cannot render here ({exc}); headless, start Python with "
                                  "MUJOCO_GL=egl (or osmesa)") from None
        else:
            self._viewer = None  # opened on the first frame, with the data it shows

    def render(self, model: mujoco.MjModel, data: mujoco.MjData, target: np.ndarray | None = None
               ) -> np.ndarray | None:
        """An (height, width, 3) uint8 frame in ``rgb_array`` mode; ``human`` updates the window, returns None."""
        self._bind(model)
        if self.render_mode == "human":
            import mujoco.viewer

            if self._viewer is None:
                self._viewer = mujoco.viewer.launch_passive(model, data, show_left_ui=False, show_right_ui=False)
            self._viewer.sync()
            return None
        assert self._renderer is not None
        self._renderer.update_scene(data, camera=self.camera)
        if target is not None:
            _add_sphere(self._renderer.scene, np.asarray(target, float), TARGET_RADIUS_M, (0.1, 1.0, 0.2, 1.0))
        return self._renderer.render().copy()

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        if self._viewer is not None:
            self._viewer.close()
            self._viewer = None
        self._model = None


def _add_sphere(scene: mujoco.MjvScene, pos: np.ndarray, radius: float, rgba: tuple[float, ...]) -> None:
    if scene.ngeom >= scene.maxgeom:
        return
    mujoco.mjv_initGeom(scene.geoms[scene.ngeom], mujoco.mjtGeom.mjGEOM_SPHERE, np.full(3, radius), pos,
                        np.eye(3).flatten(), np.asarray(rgba, np.float32))
    scene.ngeom += 1
