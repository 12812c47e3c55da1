"""Tests of the run plots: files are written and are valid images/animations."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from cbfswarm.errors import InvalidParameterError
from cbfswarm.sim.trajectory import Trajectory

pytest.importorskip("matplotlib")
Image = pytest.importorskip("PIL.Image")

from cbfswarm.sim import plots  # noqa: E402

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
GIF_MAGICS = (b"GIF87a", b"GIF89a")


def _straight_lines(count: int = 3, steps: int = 50, dt_s: float = 0.1) -> Trajectory:
    """``count`` robots moving in parallel straight lines at 0.2 m/s along +x."""
    starts = np.column_stack([np.zeros(count), 0.5 * np.arange(count)])
    velocity = np.tile([0.2, 0.0], (steps, count, 1))
    positions = starts + np.concatenate([np.zeros((1, count, 2)), np.cumsum(velocity, 0) * dt_s])
    return Trajectory(
        times_s=np.asarray(np.arange(steps + 1) * dt_s, dtype=np.float64),
        positions=positions,
        headings_rad=np.zeros((steps + 1, count)),
        desired=velocity,
        safe=velocity.copy(),
        goals=positions[-1].copy(),
        robot_ids=tuple(f"r{i}" for i in range(count)),
        safety_distance_m=0.3,
        config={},
    )


def _circle_swirl(count: int = 8, steps: int = 200, dt_s: float = 0.02) -> Trajectory:
    """Unicycles swapping across a circle by rotating half a turn while pulling in."""
    s = np.linspace(0.0, 1.0, steps + 1)[:, None]
    start_angles = 2.0 * np.pi * np.arange(count) / count
    angles = start_angles + np.pi * s
    radius = 1.0 - 0.55 * np.sin(np.pi * s)
    positions = np.stack([radius * np.cos(angles), radius * np.sin(angles)], axis=-1)
    velocity = np.diff(positions, axis=0) / dt_s
    headings = np.arctan2(velocity[..., 1], velocity[..., 0])
    return Trajectory(
        times_s=np.asarray(np.arange(steps + 1) * dt_s, dtype=np.float64),
        positions=positions,
        headings_rad=np.vstack([headings, headings[-1:]]),
        desired=velocity,
        safe=velocity.copy(),
        goals=-positions[0],
        robot_ids=tuple(f"r{i}" for i in range(count)),
        safety_distance_m=0.3,
        config={"model": "unicycle"},
    )


def _assert_png(path: Path) -> None:
    assert path.read_bytes()[:8] == PNG_MAGIC
    with Image.open(path) as image:
        assert image.format == "PNG"
        assert image.width > 0 and image.height > 0


def _gif_frames(path: Path) -> int:
    assert path.read_bytes()[:6] in GIF_MAGICS
    with Image.open(path) as image:
        assert image.format == "GIF"
        assert image.width > 0 and image.height > 0
        return int(image.n_frames)


def test_write_run_plots_writes_valid_files(tmp_path: Path) -> None:
    written = plots.write_run_plots(_straight_lines(), tmp_path / "out")
    names = [p.name for p in written]
    assert names == ["trajectories.png", "min_distance.png", "run.gif"]
    assert all(p.parent == tmp_path / "out" for p in written)
    _assert_png(written[0])
    _assert_png(written[1])
    assert _gif_frames(written[2]) > 1


def test_write_run_plots_without_gif(tmp_path: Path) -> None:
    written = plots.write_run_plots(_straight_lines(), tmp_path, gif=False)
    assert [p.name for p in written] == ["trajectories.png", "min_distance.png"]
    assert not (tmp_path / "run.gif").exists()


def test_plot_trajectories_custom_instants(tmp_path: Path) -> None:
    trajectory = _circle_swirl()
    out = plots.plot_trajectories(trajectory, tmp_path / "t.png", instants_s=[0.0, 2.0])
    _assert_png(out)
    single = plots.plot_trajectories(trajectory, tmp_path / "one.png", instants_s=[1.0])
    _assert_png(single)


@pytest.mark.parametrize("instants", [[-1.0], [100.0], []])
def test_plot_trajectories_rejects_bad_instants(tmp_path: Path, instants: list[float]) -> None:
    with pytest.raises(InvalidParameterError):
        plots.plot_trajectories(_straight_lines(), tmp_path / "t.png", instants_s=instants)


def test_the_zoom_on_ds_shows_the_deepest_breach_and_ds() -> None:
    low, high = plots.zoom_limits_m([0.17], 0.0)
    assert low < 0.17 < high and high - low == pytest.approx(2 * plots.ZOOM_MIN_HALF_WIDTH_M)
    low, high = plots.zoom_limits_m([0.17], 0.03)  # a 3 cm breach
    assert low < 0.17 - 0.03 and high > 0.17
    low, high = plots.zoom_limits_m([0.17, 0.3], 0.0)
    assert low < 0.17 and high > 0.3


def test_plot_min_distance_many(tmp_path: Path) -> None:
    runs = [("lines", _straight_lines()), ("swirl", _circle_swirl())]
    _assert_png(plots.plot_min_distance_many(runs, tmp_path / "many.png"))
    with pytest.raises(InvalidParameterError):
        plots.plot_min_distance_many([], tmp_path / "none.png")


def test_single_robot_has_no_pair_distance(tmp_path: Path) -> None:
    written = plots.write_run_plots(_straight_lines(count=1), tmp_path)
    _assert_png(written[1])
    assert _gif_frames(written[2]) > 1


def test_animate_subsamples_frames(tmp_path: Path) -> None:
    out = plots.animate(_circle_swirl(steps=200), tmp_path / "a.gif", fps=10, max_frames=30)
    assert _gif_frames(out) == 30
    few = plots.animate(_straight_lines(steps=5), tmp_path / "b.gif", max_frames=150)
    assert _gif_frames(few) == 6


@pytest.mark.parametrize(("fps", "max_frames"), [(0, 10), (10, 0)])
def test_animate_rejects_bad_arguments(tmp_path: Path, fps: int, max_frames: int) -> None:
    with pytest.raises(InvalidParameterError):
        plots.animate(_straight_lines(), tmp_path / "a.gif", fps=fps, max_frames=max_frames)


def test_importing_package_does_not_import_matplotlib() -> None:
    import subprocess

    code = "import sys, cbfswarm, cbfswarm.sim.plots; print('matplotlib' in sys.modules)"
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    )
    assert result.stdout.strip() == "False"


def test_missing_matplotlib_names_the_extra(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setitem(sys.modules, "matplotlib", None)
    for call in (
        lambda: plots.plot_trajectories(_straight_lines(), tmp_path / "t.png"),
        lambda: plots.plot_min_distance(_straight_lines(), tmp_path / "m.png"),
        lambda: plots.animate(_straight_lines(), tmp_path / "a.gif"),
    ):
        with pytest.raises(ModuleNotFoundError, match=r"cbfswarm\[plot\]"):
            call()
