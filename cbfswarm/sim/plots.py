"""Figures and animations of a recorded run (needs the ``plot`` extra).

Everything here draws on a bare :class:`matplotlib.figure.Figure` with an Agg canvas, so
no pyplot global state is touched, no display is needed, and importing :mod:`cbfswarm`
never imports matplotlib: it is loaded the first time a plot is made.

Robots are drawn as circles of radius ``Ds / 2``. Because the safety distance ``Ds`` is a
centre-to-centre distance, two robots are at least ``Ds`` apart exactly when their circles
do not overlap: overlapping circles mean the safety distance was violated.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from cbfswarm.errors import InvalidParameterError
from cbfswarm.sim.trajectory import Trajectory

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

__all__ = [
    "animate",
    "new_figure",
    "plot_min_distance",
    "plot_min_distance_many",
    "plot_trajectories",
    "require_plotting",
    "write_run_plots",
    "zoom_limits_m",
]

FloatArray = NDArray[np.float64]

_INSTALL_HINT = "plotting needs matplotlib and pillow: pip install 'cbfswarm[plot]'"
_DEFAULT_PANELS = 4
_MAX_PATH_POINTS = 400  # points per robot path in static figures
_GIF_DPI = 80
_GIF_COLOURS = 64
_BUFFER_NOTE = "circles: radius Ds/2 (overlap ⇔ closer than Ds)"


def require_plotting() -> None:
    """Import matplotlib and Pillow, or say which extra to install."""
    try:
        import matplotlib  # noqa: F401
        import PIL  # noqa: F401
    except ImportError as exc:
        raise ModuleNotFoundError(_INSTALL_HINT, name=exc.name) from exc


def new_figure(width_in: float, height_in: float) -> Figure:
    """A figure with its own Agg canvas (no pyplot, no GUI backend)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    figure = Figure(figsize=(width_in, height_in), layout="constrained")
    FigureCanvasAgg(figure)
    return figure


def _colours(count: int) -> list[tuple[float, float, float, float]]:
    """One distinct colour per robot."""
    from matplotlib import colormaps

    if count <= 10:
        cmap = colormaps["tab10"]
        return [cmap(i) for i in range(count)]
    if count <= 20:
        cmap = colormaps["tab20"]
        return [cmap(i) for i in range(count)]
    cmap = colormaps["turbo"]
    return [cmap(0.05 + 0.9 * i / (count - 1)) for i in range(count)]


def _stride(length: int, max_points: int) -> int:
    return max(1, math.ceil(length / max_points))


def _is_unicycle(trajectory: Trajectory) -> bool:
    """Whether headings are meaningful (unicycle robots) rather than constant."""
    model = str(trajectory.config.get("model", trajectory.config.get("robot_model", "")))
    if model:
        return "unicycle" in model.lower()
    headings = trajectory.headings_rad
    return bool(headings.size) and bool(np.ptp(headings, axis=0).max() > 1e-9)


def _limits(trajectory: Trajectory) -> tuple[tuple[float, float], tuple[float, float]]:
    """Common square-ish x/y limits covering every path, goal and buffer circle."""
    points = np.concatenate(
        [trajectory.positions.reshape(-1, 2), np.asarray(trajectory.goals).reshape(-1, 2)]
    )
    low = points.min(axis=0)
    high = points.max(axis=0)
    margin = 0.5 * trajectory.safety_distance_m + 0.05 * float(max(np.max(high - low), 1e-6))
    return (low[0] - margin, high[0] + margin), (low[1] - margin, high[1] + margin)


def _path_segments(trajectory: Trajectory, until: int, stride: int) -> list[FloatArray]:
    """Each robot's path from the start to state index ``until`` (inclusive)."""
    rows = np.arange(0, until + 1, stride)
    if rows[-1] != until:
        rows = np.append(rows, until)
    path = trajectory.positions[rows]  # (P, N, 2)
    return [path[:, i, :] for i in range(path.shape[1])]


def _buffers(axes: Axes, centres: FloatArray, diameter: float, colours: Sequence[Any]) -> Any:
    """Circles of radius ``diameter / 2`` around ``centres``, in data units."""
    from matplotlib.collections import EllipseCollection

    circles = EllipseCollection(
        widths=diameter,  # full widths: radius Ds/2
        heights=diameter,
        angles=0.0,
        units="xy",
        offsets=centres,
        offset_transform=axes.transData,
        facecolors=[(*c[:3], 0.25) for c in colours],
        edgecolors="black",
        linewidths=0.8,
        zorder=3,
    )
    axes.add_collection(circles)
    return circles


def _state_index(trajectory: Trajectory, instant_s: float) -> int:
    times = trajectory.times_s
    if not times[0] - 1e-9 <= instant_s <= times[-1] + 1e-9:
        raise InvalidParameterError(
            "instants_s", instant_s, f"must lie in [{times[0]:g}, {times[-1]:g}] s"
        )
    return int(np.argmin(np.abs(times - instant_s)))


def _format_distance(distance: float) -> str:
    return "n/a" if not math.isfinite(distance) else f"{distance:.3f} m"


def plot_trajectories(
    trajectory: Trajectory,
    path: str | Path,
    instants_s: Sequence[float] | None = None,
) -> Path:
    """Draw the run as a row of panels, one per instant, and save it as a PNG.

    Each panel shows every robot's path up to that instant (one colour per robot), the
    start positions (dots), the goals (crosses) and a circle of radius ``Ds / 2`` around
    each robot: non-overlapping circles mean every pair is at least ``Ds`` apart.

    Args:
        trajectory: The recorded run.
        path: Output file (format from the suffix, normally ``.png``).
        instants_s: Times to show (s). Default: 4 evenly spaced, from start to end.

    Returns:
        ``path`` as a :class:`~pathlib.Path`.
    """
    require_plotting()
    from matplotlib.lines import Line2D
    from matplotlib.patches import Circle

    times = trajectory.times_s
    if instants_s is None:
        instants = list(np.linspace(times[0], times[-1], _DEFAULT_PANELS))
    else:
        instants = [float(t) for t in instants_s]
        if not instants:
            raise InvalidParameterError("instants_s", instants_s, "needs at least one instant")
    indices = [_state_index(trajectory, t) for t in instants]
    count = trajectory.positions.shape[1]
    colours = _colours(count)
    ds = trajectory.safety_distance_m
    xlim, ylim = _limits(trajectory)
    stride = _stride(len(times), _MAX_PATH_POINTS)
    min_distance = trajectory.min_pair_distance_per_step()
    aspect = (ylim[1] - ylim[0]) / (xlim[1] - xlim[0])
    panel_in = 3.4 if len(indices) > 1 else 5.0
    figure = new_figure(panel_in * len(indices), panel_in * aspect + 1.3)
    axes_row = figure.subplots(1, len(indices), squeeze=False)[0]

    from matplotlib.collections import LineCollection

    for column, (axes, index) in enumerate(zip(axes_row, indices, strict=True)):
        for i, colour in enumerate(colours):
            axes.plot(*trajectory.goals[i], "x", color=colour, markersize=5, mew=1.5, zorder=2)
        axes.scatter(*trajectory.positions[0].T, s=10, c=colours, edgecolors="none", zorder=2)
        if index > 0:
            lines = LineCollection(
                _path_segments(trajectory, index, stride), colors=colours, linewidths=1.2
            )
            axes.add_collection(lines)
        _buffers(axes, trajectory.positions[index], ds, colours)
        distance = float(min_distance[index])
        alarm = math.isfinite(distance) and distance < ds
        axes.set_title(
            f"t = {times[index]:.2f} s\nmin distance {_format_distance(distance)}",
            fontsize=10,
            color="tab:red" if alarm else "black",
        )
        axes.set_xlim(*xlim)
        axes.set_ylim(*ylim)
        axes.set_aspect("equal", adjustable="box")
        axes.set_xlabel("x (m)")
        if column == 0:
            axes.set_ylabel("y (m)")
        else:
            axes.tick_params(labelleft=False)
        axes.grid(True, linewidth=0.4, alpha=0.4)

    handles = [
        Line2D([], [], color="0.3", linewidth=1.2, label="path (one colour per robot)"),
        Line2D([], [], color="0.3", marker="o", linestyle="none", markersize=4, label="start"),
        Line2D([], [], color="black", marker="x", linestyle="none", label="goal"),
        Circle((0, 0), 1, facecolor=(0.5, 0.5, 0.5, 0.25), edgecolor="black", label=_BUFFER_NOTE),
    ]
    figure.legend(handles=handles, loc="outside lower center", ncols=4, fontsize=8, frameon=False)
    heading = f"{count} robots, safety distance Ds = {ds:g} m"
    if np.isfinite(min_distance).any():
        closest = int(np.argmin(min_distance))
        heading += (
            f"; closest approach {_format_distance(float(min_distance[closest]))}"
            f" at t = {times[closest]:.2f} s"
        )
    figure.suptitle(heading, fontsize=11)
    out = Path(path)
    figure.savefig(out, dpi=110)
    return out


ZOOM_MIN_HALF_WIDTH_M = 0.005
"""The zoomed panel of ``min_distance.png`` spans at least Ds - this to Ds + this (m)."""


def zoom_limits_m(safety_distances_m: Sequence[float], deepest_m: float) -> tuple[float, float]:
    """y-limits (m) of the zoom on Ds: from below the deepest breach (``deepest_m``
    below Ds, 0 without one) to as far above the largest Ds, at least
    :data:`ZOOM_MIN_HALF_WIDTH_M` either side."""
    low_ds, high_ds = min(safety_distances_m), max(safety_distances_m)
    half = max(ZOOM_MIN_HALF_WIDTH_M, 1.25 * deepest_m, high_ds - low_ds)
    return low_ds - half, high_ds + half


def plot_min_distance_many(
    runs: Sequence[tuple[str, Trajectory]],
    path: str | Path,
) -> Path:
    """Smallest centre-to-centre distance over time for several runs, with the safety
    distance ``Ds`` marked and everything below it shaded red.

    Two panels: the whole range, and a zoom on ``Ds`` (down to the deepest breach, or at
    least :data:`ZOOM_MIN_HALF_WIDTH_M` either side), so that a breach of a millimetre is
    as visible as one of a centimetre. The legend gives each run's minimum and the
    steps spent below ``Ds`` (by more than 1e-9 m, as the metrics count them).

    Args:
        runs: ``(label, trajectory)`` pairs; each label goes into the legend.
        path: Output file (normally ``.png``).

    Returns:
        ``path`` as a :class:`~pathlib.Path`.
    """
    if not runs:
        raise InvalidParameterError("runs", runs, "needs at least one trajectory")
    require_plotting()
    figure = new_figure(7.0, 5.6)
    full, zoom = figure.subplots(2, 1, height_ratios=(1.0, 1.2))
    top = 0.0
    safety = sorted({trajectory.safety_distance_m for _, trajectory in runs})
    deepest = 0.0  # largest depth below its Ds over all runs (m)
    for label, trajectory in runs:
        distance = trajectory.min_pair_distance_per_step()
        finite = np.isfinite(distance)
        if finite.any():
            top = max(top, float(distance[finite].max()))
        worst = float(distance.min()) if finite.any() else math.inf
        ds = trajectory.safety_distance_m
        below = int(np.count_nonzero(distance[finite] < ds - 1e-9))
        if math.isfinite(worst):
            deepest = max(deepest, ds - worst)
        shown = f"{worst:.4f} m" if math.isfinite(worst) else "n/a"  # mm matter here
        text = f"{label} (min {shown}, {below} steps below Ds)"
        for axes in (full, zoom):
            axes.plot(trajectory.times_s, distance, linewidth=1.3, label=text)
    for axes, (low, high) in (
        (full, (0.0, 1.08 * max(top, safety[-1]) if top > 0 else 1.0)),
        (zoom, zoom_limits_m(safety, deepest)),
    ):
        for ds in safety:
            axes.axhline(ds, color="tab:red", linestyle="--", linewidth=1.0)
            axes.axhspan(low, ds, color="tab:red", alpha=0.08, linewidth=0)
        axes.set_ylim(low, high)
        axes.set_ylabel("min pair distance (m)")
        axes.grid(True, linewidth=0.4, alpha=0.5)
    zoom.set_xlabel("time (s)")
    zoom.set_title(
        f"zoom on Ds = {', '.join(f'{ds:g}' for ds in safety)} m (shaded: closer than Ds)",
        fontsize=9,
    )
    full.set_title("Smallest centre-to-centre distance between any two robots", fontsize=10)
    full.legend(fontsize=8, loc="best")
    out = Path(path)
    figure.savefig(out, dpi=110)
    return out


def plot_min_distance(trajectory: Trajectory, path: str | Path, label: str = "run") -> Path:
    """Smallest centre-to-centre distance over time, with the safety distance ``Ds``.

    Returns:
        ``path`` as a :class:`~pathlib.Path`.
    """
    return plot_min_distance_many([(label, trajectory)], path)


def animate(
    trajectory: Trajectory,
    path: str | Path,
    fps: int = 20,
    max_frames: int = 150,
) -> Path:
    """Write an animated GIF of the run.

    Robots are circles of radius ``Ds / 2`` (overlap means closer than ``Ds``) with a
    trail of their path so far; unicycle robots also get a heading tick. States are
    subsampled evenly to at most ``max_frames`` frames (first and last always included).

    The static part (axes, grid, goals) is rendered once and only the moving artists are
    redrawn per frame (matplotlib blitting); frames share one palette, so a 32-robot,
    1000-step run animates in about a second.

    Args:
        trajectory: The recorded run.
        path: Output ``.gif`` file.
        fps: Frames per second of the GIF.
        max_frames: Upper bound on the number of frames.

    Returns:
        ``path`` as a :class:`~pathlib.Path`.
    """
    if fps <= 0:
        raise InvalidParameterError("fps", fps, "must be positive")
    if max_frames < 1:
        raise InvalidParameterError("max_frames", max_frames, "must be at least 1")
    require_plotting()
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.collections import LineCollection
    from PIL import Image

    times = trajectory.times_s
    positions = trajectory.positions
    count = positions.shape[1]
    frames = np.unique(np.linspace(0, len(times) - 1, min(max_frames, len(times))).round())
    colours = _colours(count)
    ds = trajectory.safety_distance_m
    xlim, ylim = _limits(trajectory)
    min_distance = trajectory.min_pair_distance_per_step()
    unicycle = _is_unicycle(trajectory)
    stride = _stride(len(times), _MAX_PATH_POINTS)

    aspect = (ylim[1] - ylim[0]) / (xlim[1] - xlim[0])
    figure = new_figure(5.0, min(5.0 * aspect, 8.0) + 0.6)
    figure.set_dpi(_GIF_DPI)
    axes = figure.add_subplot()
    axes.set_xlim(*xlim)
    axes.set_ylim(*ylim)
    axes.set_aspect("equal", adjustable="box")
    axes.set_xlabel("x (m)")
    axes.set_ylabel("y (m)")
    axes.grid(True, linewidth=0.4, alpha=0.4)
    for i, colour in enumerate(colours):
        axes.plot(*trajectory.goals[i], "x", color=colour, markersize=4)
    axes.text(0.01, 0.01, _BUFFER_NOTE, transform=axes.transAxes, fontsize=7, color="0.3")
    title = axes.set_title(f"t = {times[-1]:.2f} s   min distance 0.000 m   (Ds = {ds:g} m)")
    title.set_fontsize(10)
    trails = LineCollection([], colors=colours, linewidths=1.0, alpha=0.7)
    axes.add_collection(trails)
    circles = _buffers(axes, positions[0], ds, colours)
    ticks = LineCollection([], colors="black", linewidths=1.2, zorder=4)
    axes.add_collection(ticks)
    moving = [trails, circles, ticks, title]

    # Lay the figure out once, then freeze it so frames only redraw the moving artists.
    figure.draw_without_rendering()
    figure.set_layout_engine("none")
    for artist in moving:
        artist.set_animated(True)
    canvas = figure.canvas
    assert isinstance(canvas, FigureCanvasAgg)
    canvas.draw()
    background = canvas.copy_from_bbox(figure.bbox)

    images = []
    for index in (int(f) for f in frames):
        centres = positions[index]
        circles.set_offsets(centres)
        trails.set_segments(_path_segments(trajectory, index, stride))
        if unicycle:
            heading = trajectory.headings_rad[index]
            tips = centres + 0.5 * ds * np.column_stack([np.cos(heading), np.sin(heading)])
            ticks.set_segments(list(np.stack([centres, tips], axis=1)))
        distance = float(min_distance[index])
        alarm = math.isfinite(distance) and distance < ds
        title.set_text(
            f"t = {times[index]:.2f} s   min distance {_format_distance(distance)}"
            f"   (Ds = {ds:g} m)"
        )
        title.set_color("tab:red" if alarm else "black")
        canvas.restore_region(background)
        for artist in moving:
            figure.draw_artist(artist)
        rgba = np.asarray(canvas.buffer_rgba())
        images.append(Image.fromarray(rgba[..., :3].copy()))

    # One palette for all frames (from the last, most populated frame): fast, small, and
    # no colour flicker between frames.
    palette = images[-1].quantize(colors=_GIF_COLOURS, method=Image.Quantize.MEDIANCUT)
    indexed = [image.quantize(palette=palette, dither=Image.Dither.NONE) for image in images]
    out = Path(path)
    indexed[0].save(
        out,
        format="GIF",
        save_all=True,
        append_images=indexed[1:],
        duration=round(1000 / fps),
        loop=0,
        optimize=False,
    )
    return out


def write_run_plots(trajectory: Trajectory, out_dir: str | Path, gif: bool = True) -> list[Path]:
    """Write ``trajectories.png``, ``min_distance.png`` and (if ``gif``) ``run.gif``.

    Args:
        trajectory: The recorded run.
        out_dir: Directory to write into (created if missing).
        gif: Whether to also write the animation.

    Returns:
        The paths written, in that order.
    """
    directory = Path(out_dir)
    directory.mkdir(parents=True, exist_ok=True)
    written = [
        plot_trajectories(trajectory, directory / "trajectories.png"),
        plot_min_distance(trajectory, directory / "min_distance.png"),
    ]
    if gif:
        written.append(animate(trajectory, directory / "run.gif"))
    return written
