"""Watching a legged robot without a display: offscreen frames of a run, written as a GIF.

MuJoCo renders through EGL here (headless; MUJOCO_GL chooses, and must be set before MuJoCo
loads, so this module sets it unless the user did). A camera follows the torso. Frames are
taken every 1/fps of sim time, up to `seconds` of it, and the GIF plays at sim speed.
"""
from __future__ import annotations

import os
from pathlib import Path

os.environ.setdefault('MUJOCO_GL', 'egl')

import mujoco  # noqa: E402  (after MUJOCO_GL)
import numpy as np  # noqa: E402

# Camera distance from the torso (m), per robot: the Ant spans about 1 m, Barkour 0.5 m.
CAMERA_DISTANCE = {'ant': 3.0, 'barkour': 1.3}


class VideoError(RuntimeError):
    """No frame can be rendered (no OpenGL for MuJoCo) or the GIF cannot be written."""


class GifRecorder:
    """Frames of one run, rendered when due by sim time, and written once at `close`."""

    def __init__(self, path: Path | str, robot: str, fps: float = 20.0, seconds: float = 10.0,
                 width: int = 320, height: int = 240) -> None:
        if fps <= 0 or seconds <= 0:
            raise ValueError(f'fps and seconds must be positive, got {fps} and {seconds}')
        self.path = Path(path)
        if self.path.suffix.lower() != '.gif':
            raise ValueError(f'{self.path}: the video is written as a GIF; name it *.gif')
        self.fps, self.seconds = fps, seconds
        self.size = width, height
        self.frames: list[np.ndarray] = []
        self._renderers: dict[int, mujoco.Renderer] = {}
        self._camera = mujoco.MjvCamera()
        self._camera.type = mujoco.mjtCamera.mjCAMERA_TRACKING
        self._camera.trackbodyid = 1  # the torso: the first body after the world
        self._camera.distance = CAMERA_DISTANCE[robot]
        self._camera.elevation, self._camera.azimuth = -20.0, 120.0

    @property
    def full(self) -> bool:
        return len(self.frames) >= round(self.seconds * self.fps)

    def add(self, model: mujoco.MjModel, data: mujoco.MjData, sim_time_s: float) -> None:
        """Render a frame of `data` if one is due at `sim_time_s` (seconds since the start)."""
        if self.full or sim_time_s * self.fps < len(self.frames) - 1e-6:
            return  # the frame of this moment is taken
        renderer = self.renderer(model)
        renderer.update_scene(data, self._camera)
        self.frames.append(renderer.render().copy())

    def renderer(self, model: mujoco.MjModel) -> mujoco.Renderer:
        """The renderer of `model` (one per model: the payload's or the legs' z); VideoError
        where MuJoCo cannot render offscreen, so a node can ask before its run starts."""
        renderer = self._renderers.get(id(model))
        if renderer is None:
            try:
                renderer = mujoco.Renderer(model, self.size[1], self.size[0])
            except Exception as error:  # noqa: BLE001  (GL errors have no common type)
                raise VideoError(f'cannot render offscreen ({error}); MuJoCo needs EGL or '
                                 'OSMesa (Debian: libegl1; then MUJOCO_GL=egl)') from None
            self._renderers[id(model)] = renderer
        return renderer

    def close(self) -> Path | None:
        """Write the GIF (None when no frame was taken) and free the renderers."""
        from PIL import Image
        for renderer in self._renderers.values():
            renderer.close()
        self._renderers.clear()
        if not self.frames:
            return None
        self.path.parent.mkdir(parents=True, exist_ok=True)
        images = [Image.fromarray(frame) for frame in self.frames]
        images[0].save(self.path, save_all=True, append_images=images[1:], loop=0,
                       duration=round(1000 / self.fps))
        self.frames = []
        return self.path
