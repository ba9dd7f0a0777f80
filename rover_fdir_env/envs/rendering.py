"""``rgb_array`` frames of a RoverFDIR episode: the path driven and the residuals so far.

matplotlib (Agg canvas, no pyplot state) is imported only when a frame is drawn.  The frame is
1200 x 675 pixels with 9-11 pt text, so it reads at its own size in a video or a notebook.
"""

from __future__ import annotations

import numpy as np

from ..scenarios import Scenario

# Residual panels: (title, name prefix, name suffix) of the residuals each panel draws.
PANELS = (
    ("output residuals against the model (measured - forward)", "output.", ":measured-forward"),
    ("model-free output residuals (measured - redundant)", "output.", ":measured-redundant"),
    ("input residuals [V]", "input.", "-measured"),
    ("process residuals [N m]", "process.", "-forward"),
)
FRAME_SIZE = (12.0, 6.75)  # in: 1200 x 675 pixels at FRAME_DPI
FRAME_DPI = 100
LEGEND_ENTRIES = 3  # per panel: the residuals largest at the current time


def _short(name: str) -> str:
    """``output.accel_x:measured-forward`` -> ``accel_x``; ``input.voltage_left:invsim_imu-...``
    -> ``voltage_left (invsim_imu)``."""
    head, pair = name.split(":")
    variable = head.split(".", 1)[1]
    estimate, reference = pair.split("-")
    return variable if estimate == "measured" else f"{variable} ({estimate})"


def figure_pixels(figure) -> np.ndarray:
    """A figure drawn off-screen as ``(H, W, 3)`` uint8 pixels (no global backend is set)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    canvas = FigureCanvasAgg(figure)
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()


def frame_figure(
    scenario: Scenario,
    history: dict[str, list],
    step_names: tuple[str, ...],
    label: str,
    time: float,
):
    """The frame as a :class:`matplotlib.figure.Figure`: the path so far and four residual panels.

    Nothing from the future shows: the true class and the onset line appear only once the fault
    acts (``label`` is the episode's class; before its onset the title says no fault yet).
    """
    from matplotlib.figure import Figure

    figure = Figure(figsize=FRAME_SIZE, dpi=FRAME_DPI, layout="constrained")
    grid = figure.add_gridspec(len(PANELS), 2, width_ratios=(1.0, 1.6))
    path_axes = figure.add_subplot(grid[:, 0])
    start = scenario.start_pose[:2]
    waypoints = np.array([start, *scenario.waypoints])
    path_axes.plot(waypoints[:, 0], waypoints[:, 1], "o--", color="0.6", label="waypoints")
    if history["position"]:
        track = np.array(history["position"])
        path_axes.plot(track[:, 0], track[:, 1], color="tab:blue", label="rover (measured)")
        path_axes.plot(track[-1, 0], track[-1, 1], "o", color="tab:blue")
    path_axes.set_aspect("equal", adjustable="datalim")
    path_axes.set_xlabel("x [m]")
    path_axes.set_ylabel("y [m]")
    onsets = [f.onset for f in scenario.faults if f.onset <= time]
    truth = f"{label} since {min(onsets):.2f} s" if onsets else "no fault yet"
    path_axes.set_title(f"t = {time:.2f} s    truth: {truth}", fontsize=11)
    path_axes.legend(fontsize=9, loc="best")
    times = np.array(history["time"])
    residuals = np.array(history["residuals"]).reshape(len(times), len(step_names))
    for row, (title, prefix, suffix) in enumerate(PANELS):
        axes = figure.add_subplot(grid[row, 1])
        columns = [
            i
            for i, name in enumerate(step_names)
            if name.startswith(prefix) and name.endswith(suffix)
        ]
        if len(times) and columns:
            lines = axes.plot(times, residuals[:, columns], linewidth=0.9)
            largest = np.argsort(-np.abs(residuals[-1, columns]))[:LEGEND_ENTRIES]
            axes.legend(
                [lines[k] for k in largest],
                [_short(step_names[columns[k]]) for k in largest],
                fontsize=8,
                loc="best",
                title="largest now",
                title_fontsize=8,
            )
        for onset in onsets:
            axes.axvline(onset, color="k", linestyle=":", linewidth=1.0)
        axes.set_xlim(0.0, max(scenario.duration, time, 1e-3))
        axes.set_title(title, fontsize=10)
        axes.tick_params(labelsize=9)
        axes.grid(alpha=0.3)
        if row < len(PANELS) - 1:
            axes.tick_params(labelbottom=False)
    figure.axes[-1].set_xlabel("time [s]", fontsize=10)
    return figure
