"""Pictures of the MuJoCo world: an off-screen snapshot of the grasp at the start and at the end
of a turn, and MuJoCo's live viewer during it (``align-ctrl sim --snapshot`` and ``--view``).

A module of its own, imported only when a picture is asked for: MuJoCo picks its OpenGL back
end once, from ``MUJOCO_GL``, at its first import, so :func:`prefer_headless_gl` must run
before anything imports mujoco (without a display it chooses EGL; with one, GLFW stays). The
picture thickens the two visual axes (``gripper_axis`` blue more than ``valve_axis`` red), so
that where they coincide the blue one is still seen around the red one.
"""

from __future__ import annotations

import math
import os
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from align_ctrl.observers import LoopObserver, TickRecord

# What to do when no OpenGL back end works: the one message every failure ends with.
NO_GL_FIX = (
    "set MUJOCO_GL=egl (Debian: apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri) or"
    " MUJOCO_GL=osmesa (libosmesa6)"
)

# The free camera: at the valve mount from the arm's side, slightly above; the grasp fits
# (distance m, azimuth and elevation deg).
CAMERA = {"distance": 0.45, "azimuth": 135.0, "elevation": -20.0}
# One view, px (within the model's off-screen buffer, 800 × 600 in build_mjcf's <visual>).
VIEW_WIDTH_PX = 640
VIEW_HEIGHT_PX = 480
TITLE_BAND_PX = 40  # above the two views, for their labels
# The snapshot file: two views side by side under their labels.
SNAPSHOT_WIDTH_PX = 2 * VIEW_WIDTH_PX
SNAPSHOT_HEIGHT_PX = VIEW_HEIGHT_PX + TITLE_BAND_PX
_DPI = 100
# Picture-only thickening of the axes (1.5 mm in the model: a hairline at 0.45 m).
_AXIS_SCALE = {"gripper_axis": 2.2, "valve_axis": 1.3}


class RenderUnavailable(RuntimeError):
    """No OpenGL back end could render off-screen; the message says how to get one."""


def has_display() -> bool:
    """Whether a window can be opened here (an X11 or Wayland display is named)."""
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def prefer_headless_gl() -> None:
    """Choose EGL when ``MUJOCO_GL`` is unset and there is no display (GLFW needs one); call
    it before the process's first ``import mujoco``."""
    if not os.environ.get("MUJOCO_GL") and not has_display():
        os.environ["MUJOCO_GL"] = "egl"


def _first_line(text: object) -> str:
    return (str(text).strip().splitlines() or [""])[0]


def _unavailable(error: BaseException, caught: Sequence = ()) -> RenderUnavailable:
    """The one-line error of a back end that does not work, with its first warning (where
    GLFW says why)."""
    backend = os.environ.get("MUJOCO_GL") or "glfw (MuJoCo's default)"
    reason = f"{type(error).__name__}: {_first_line(error)}"
    if caught:
        reason += f"; {_first_line(caught[0].message)}"
    return RenderUnavailable(
        f"cannot render the MuJoCo scene off-screen (MUJOCO_GL={backend}; {reason}). Fix: "
        + NO_GL_FIX
    )


def _renderer(model: Any, height_px: int, width_px: int) -> Any:
    """A ``mujoco.Renderer``, or :class:`RenderUnavailable` when no back end works."""
    prefer_headless_gl()
    with warnings.catch_warnings(record=True) as caught:  # into the message, not on stderr
        warnings.simplefilter("always")
        try:
            import mujoco

            return mujoco.Renderer(model, height_px, width_px)
        except Exception as error:  # ImportError, RuntimeError, mujoco.FatalError, …
            raise _unavailable(error, caught) from None


def check_offscreen_gl() -> None:
    """:class:`RenderUnavailable` now, before a run, if a tiny empty model cannot render."""
    prefer_headless_gl()
    try:
        import mujoco

        model = mujoco.MjModel.from_xml_string("<mujoco><worldbody/></mujoco>")
    except Exception as error:  # an invalid MUJOCO_GL fails the import itself
        raise _unavailable(error) from None
    renderer = _renderer(model, 16, 16)
    try:
        renderer.update_scene(mujoco.MjData(model))
        renderer.render()
    except Exception as error:
        raise _unavailable(error) from None
    finally:
        renderer.close()


@dataclass(frozen=True)
class Frame:
    """One rendered view (H × W × 3, uint8) and the truth it shows."""

    image: NDArray[np.uint8]
    t_s: float
    misalignment_deg: float
    valve_angle_rad: float


class Snapshotter:
    """Renders the grasp of a :class:`sim.mujoco_world.MujocoPlant` from the ``CAMERA``
    view, one :class:`Frame` per :meth:`capture`; one GL context until :meth:`close`."""

    def __init__(self, plant: Any) -> None:
        self.plant = plant
        self._renderer = _renderer(plant.model, VIEW_HEIGHT_PX, VIEW_WIDTH_PX)
        import mujoco

        self._geom = mujoco.mjtObj.mjOBJ_GEOM
        self.camera = camera = mujoco.MjvCamera()
        camera.type = mujoco.mjtCamera.mjCAMERA_FREE
        camera.lookat[:] = plant.p_base_valve
        for name, value in CAMERA.items():
            setattr(camera, name, value)
        self._axis_scale = {plant.model.geom(name).id: s for name, s in _AXIS_SCALE.items()}

    def capture(self) -> Frame:
        renderer = self._renderer
        try:
            renderer.update_scene(self.plant.data, camera=self.camera)
            for geom in renderer.scene.geoms[: renderer.scene.ngeom]:
                scale = self._axis_scale.get(int(geom.objid))
                if scale is not None and geom.objtype == self._geom:
                    geom.size[0] *= scale  # a cylinder's radius; its length is size[2]
                    geom.size[1] *= scale
            image = renderer.render().copy()
        except Exception as error:  # a context that was made but cannot draw
            raise _unavailable(error) from None
        truth = self.plant.truth()
        return Frame(image, float(truth.t), math.degrees(truth.tilt_rad), float(truth.alpha_rad))

    def close(self) -> None:
        self._renderer.close()


_LEGEND = "blue: gripper axis z_G   red: valve axis"
_LEGEND_STYLE = {"fontsize": 9, "color": "black"}
_LEGEND_BOX = {"facecolor": "white", "alpha": 0.75, "edgecolor": "none"}


def write_side_by_side(views: Sequence[tuple[str, Frame]], path: str | os.PathLike) -> None:
    """The ``(name, frame)`` views side by side under their labels as one PNG (two views:
    ``SNAPSHOT_WIDTH_PX`` × ``SNAPSHOT_HEIGHT_PX``; Agg canvas, no pyplot)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    width_px, height_px = VIEW_WIDTH_PX * len(views), SNAPSHOT_HEIGHT_PX
    figure = Figure(figsize=(width_px / _DPI, height_px / _DPI), dpi=_DPI, facecolor="white")
    FigureCanvasAgg(figure)
    share, label_y = 1.0 / len(views), 1.0 - 0.5 * TITLE_BAND_PX / height_px
    for i, (name, frame) in enumerate(views):
        axes = figure.add_axes((i * share, 0.0, share, VIEW_HEIGHT_PX / height_px))
        axes.imshow(frame.image, interpolation="nearest")
        axes.set_axis_off()
        label = (
            f"{name}: misalignment {frame.misalignment_deg:.3f}°   (t = {frame.t_s:.2f} s,"
            f" valve {frame.valve_angle_rad / (2.0 * math.pi):+.3f} turn)"
        )
        figure.text((i + 0.5) * share, label_y, label, ha="center", va="center", fontsize=12)
        axes.text(0.01, 0.015, _LEGEND, transform=axes.transAxes, bbox=_LEGEND_BOX, **_LEGEND_STYLE)
    figure.savefig(Path(path), format="png", dpi=_DPI)


class ViewerSync(LoopObserver):
    """MuJoCo's passive viewer during the run, synced every ``every_ticks`` control ticks (a
    sync copies the scene: every tick would slow the loop); closing it does not stop the run."""

    name = "viewer"

    def __init__(self, plant: Any, every_ticks: int) -> None:
        import glfw  # the viewer's windowing library (a dependency of mujoco)
        import mujoco.viewer

        self.every_ticks = max(1, int(every_ticks))
        # The viewer ends the process when GLFW cannot start: start it first, for a clean error.
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            started = glfw.init()
        if not started:
            reason = _first_line(caught[0].message) if caught else "GLFW did not start"
            raise RenderUnavailable(
                f"--view: cannot open a window on the display ({reason}); use --snapshot FILE.png"
            )
        try:
            self.handle = mujoco.viewer.launch_passive(plant.model, plant.data)
        except Exception as error:
            raise RenderUnavailable(
                f"--view: cannot open MuJoCo's viewer ({type(error).__name__}:"
                f" {_first_line(error)}); use --snapshot FILE.png"
            ) from None

    def on_tick(self, record: TickRecord) -> None:
        handle = self.handle
        if record.k % self.every_ticks == 0 and handle is not None and handle.is_running():
            handle.sync()

    def on_end(self, result: Any) -> None:
        self.close()

    def close(self) -> None:
        """Close the viewer's window (once; the run's end and the clean-up both call it)."""
        if self.handle is not None:
            self.handle.close()
            self.handle = None
