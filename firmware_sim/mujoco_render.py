"""Offscreen frames of the MuJoCo plant as PNG files (`armbridge sim --plant mujoco --render DIR`).

MuJoCo renders offscreen through EGL (MUJOCO_GL=egl, the default set here: Debian's libegl1 + a Mesa
driver) or OSMesa (MUJOCO_GL=osmesa: libosmesa6); the variable must be set before mujoco is first
imported, so `prepare_gl()` is called before the plant is built. Without either, RenderError says what to
install. Frames are written at `fps` of device time, named frame_<device time in ms, 8 digits>.png.
Writing a frame takes milliseconds: in real time that shows as simulator stalls (docs/simulator.md).
"""

from __future__ import annotations

import os
from pathlib import Path

GL_HELP = ("offscreen rendering needs EGL (apt-get install libegl1 libgl1-mesa-dri; MUJOCO_GL=egl, the "
           "default) or OSMesa (apt-get install libosmesa6; MUJOCO_GL=osmesa)")


class RenderError(ValueError):
    """No offscreen GL, or the frame folder cannot be written."""


_LATE = False  # mujoco was imported before prepare_gl: its GL backend is already chosen


def prepare_gl() -> None:
    """Choose EGL unless the caller chose (MUJOCO_GL); before mujoco is imported."""
    global _LATE
    import sys
    _LATE = _LATE or ("mujoco" in sys.modules and "MUJOCO_GL" not in os.environ)
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])


class FrameWriter:
    """PNG frames of `plant` (armbridge.firmware_sim.mujoco_plant.MujocoPlant) into `folder`."""

    def __init__(self, plant, folder: str | Path, fps: float = 10.0, width: int = 640, height: int = 480):
        import mujoco
        self.folder = Path(folder)
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise RenderError(f"--render {folder}: {err.strerror or err}") from err
        self.plant = plant
        self.period_us = int(round(1e6 / fps))
        self._next_us = 0
        self.frames = 0
        self._size = (height, width)
        # a GL context belongs to the thread that made it current: probed here (a clear error before the
        # link opens), the real one made by the thread that renders (the simulator's loop)
        self._renderer = None
        self._new_renderer().close()
        cam = self._camera = mujoco.MjvCamera()
        cam.lookat[:] = (0.35, 0.1, -0.1)   # m: between the shoulder and the table
        cam.distance, cam.azimuth, cam.elevation = 1.6, 210.0, -25.0

    def _new_renderer(self):
        import mujoco
        try:
            return mujoco.Renderer(self.plant.model, *self._size)
        except Exception as err:  # the GL backends raise their own types (OpenGL.error, RuntimeError)
            late = (" mujoco was imported before the renderer chose its backend: set MUJOCO_GL=egl before "
                    "importing it;") if _LATE else ""
            raise RenderError(f"{GL_HELP} (MUJOCO_GL={os.environ.get('MUJOCO_GL')}:{late} "
                              f"{type(err).__name__} {err})") from err

    def maybe_write(self, t_us: int) -> None:
        """Write a frame if one is due at device time t_us."""
        if t_us < self._next_us:
            return
        self._next_us = t_us + self.period_us
        from matplotlib import image  # Agg: no display needed
        if self._renderer is None:
            self._renderer = self._new_renderer()
        self._renderer.update_scene(self.plant.data, camera=self._camera)
        image.imsave(self.folder / f"frame_{t_us // 1000:08d}.png", self._renderer.render())
        self.frames += 1

