"""Pictures of a command: a video from MuJoCo's offscreen renderer and a timeline plot.

Offscreen rendering needs an OpenGL context without a display: OSMesa (software; Debian's
``libosmesa6``) or EGL (a GPU driver). When ``MUJOCO_GL`` is not set and there is no
display, :func:`select_gl_backend` picks OSMesa if its library is installed, else EGL.
When none works, :class:`RenderUnavailable` says what to install; the command still runs.

Videos are GIFs (Pillow, through imageio, which Meta-World already needs); with
``imageio-ffmpeg`` installed a ``.mp4`` path writes MP4. The timeline is drawn with
matplotlib (a dependency of the package).
"""

from __future__ import annotations

import ctypes.util
import os
from pathlib import Path

import numpy as np

from legion.errors import LegionError

INSTALL_HINT = (
    "offscreen rendering needs OSMesa or EGL: on Debian/Ubuntu `apt-get install libosmesa6` "
    "(then MUJOCO_GL=osmesa), or a GPU driver with EGL (MUJOCO_GL=egl)"
)


class RenderUnavailable(LegionError):
    """Offscreen rendering does not work here (no OpenGL context)."""


def select_gl_backend() -> str | None:
    """The OpenGL backend MuJoCo renders with: ``MUJOCO_GL`` when set, else ``glfw`` with
    a display, else ``osmesa`` or ``egl`` when their library is installed (and, when MuJoCo
    has not created a context yet, switched to), else ``None``."""
    chosen = os.environ.get("MUJOCO_GL", "").strip().lower()
    if chosen:
        return chosen
    if os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"):
        return "glfw"
    for backend, library in (("osmesa", "OSMesa"), ("egl", "EGL")):
        if ctypes.util.find_library(library) is None:
            continue
        platform = os.environ.get("PYOPENGL_PLATFORM")
        if platform and platform != backend:
            continue
        try:
            from mujoco import gl_context

            module = __import__(f"mujoco.{backend}", fromlist=["GLContext"])
            gl_context.GLContext = module.GLContext
        except Exception:  # noqa: BLE001 - any failure means: try the next backend
            continue
        return backend
    return None


class VideoRecorder:
    """Collects frames of a simulation every ``every`` env steps and writes a video."""

    def __init__(
        self,
        path: str | Path,
        *,
        width: int = 320,
        height: int = 240,
        every: int = 5,
        fps: int = 20,
        camera: str | None = None,
    ) -> None:
        self.path = Path(path)
        self.width, self.height = int(width), int(height)
        self.every = max(1, int(every))
        self.fps = int(fps)
        self.camera = camera
        self.frames: list[np.ndarray] = []
        self._renderer = None
        self._count = 0
        self.backend: str | None = None

    def open(self, model) -> None:
        """Create the renderer now (raises :class:`RenderUnavailable` when it cannot)."""
        if self._renderer is None:
            self._renderer = self._open(model)

    def _open(self, model):
        import mujoco

        self.backend = select_gl_backend()
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, self.width)
        model.vis.global_.offheight = max(model.vis.global_.offheight, self.height)
        try:
            renderer = mujoco.Renderer(model, self.height, self.width)
        except Exception as err:  # noqa: BLE001 - GL failures come in many types
            raise RenderUnavailable(f"{INSTALL_HINT} ({type(err).__name__}: {err})") from None
        # Shadows and reflections double the cost of software rendering for little gain.
        renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
        renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
        if self.camera is None:
            cam = mujoco.MjvCamera()
            cam.type = mujoco.mjtCamera.mjCAMERA_FREE
            cam.lookat[:] = (0.0, 0.68, 0.1)
            cam.distance = 1.75
            cam.azimuth = 170.0
            cam.elevation = -45.0
            self._cam = cam
        else:
            self._cam = self.camera
        return renderer

    def capture(self, model, data) -> None:
        if self._count % self.every == 0:
            if self._renderer is None:
                self._renderer = self._open(model)
            self._renderer.update_scene(data, camera=self._cam)
            self.frames.append(self._renderer.render().copy())
        self._count += 1

    def close(self) -> Path | None:
        """Write the video (``None`` when no frame was captured)."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        if not self.frames:
            return None
        import imageio.v2 as imageio

        self.path.parent.mkdir(parents=True, exist_ok=True)
        if self.path.suffix == ".mp4":
            imageio.mimwrite(self.path, self.frames, fps=self.fps)
        else:
            imageio.mimwrite(self.path, self.frames, duration=1000 / self.fps, loop=0)
        return self.path


def plot_timeline(record, path: str | Path) -> Path:
    """A timeline of the command: one row per subtask, the policy's steps (green on
    success, red otherwise) and the return home (grey), on the command's env-step axis."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise LegionError(
            "the timeline plot needs matplotlib, a dependency of legion: pip install matplotlib"
        ) from None
    path = Path(path)
    n = len(record.subtasks)
    fig, ax = plt.subplots(figsize=(9, 0.55 * n + 1.9))
    for i, s in enumerate(record.subtasks):
        y = n - 1 - i
        colour = "#3a9d5d" if s.success else "#c8423b"
        ax.barh(y, s.steps, left=s.start_step, color=colour, height=0.6)
        ax.barh(y, s.return_steps, left=s.start_step + s.steps, color="#b9b9b9", height=0.6)
        parts = [f"{s.steps} steps" + (" ✓" if s.success else " ✗")]
        if s.knowledge_component is not None:
            parts.append(f"k={s.knowledge_component}")
        if s.end_state is not None:
            parts.append("end ok" if s.end_state else "end failed")
        ax.text(
            s.start_step + s.steps + s.return_steps + 8,
            y,
            ", ".join(parts),
            va="center",
            fontsize=8,
        )
    ax.set_yticks(range(n))
    ax.set_yticklabels([s.task.split("/", 1)[1] for s in reversed(record.subtasks)], fontsize=9)
    ax.set_xlabel("env step of the command")
    total = max((s.start_step + s.steps + s.return_steps for s in record.subtasks), default=1)
    ax.set_xlim(0, total * 1.25 + 10)
    verdict = "success" if record.success else "failure"
    title = record.command or record.plan or record.scene
    ax.set_title(f"{title!r} on {record.scene} with {record.policy}: {verdict}", fontsize=10)
    from matplotlib.patches import Patch

    handles = [
        Patch(color="#3a9d5d", label="subtask, success"),
        Patch(color="#c8423b", label="subtask, failure"),
        Patch(color="#b9b9b9", label="return home"),
    ]
    ax.legend(
        handles=handles,
        loc="upper center",
        bbox_to_anchor=(0.5, -0.16 if n > 3 else -0.3),
        ncol=3,
        fontsize=8,
        frameon=False,
    )
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
