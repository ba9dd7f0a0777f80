"""``rgb_array`` frames of a RoverFDIR episode: the path driven and the residuals so far.

matplotlib (Agg canvas, no pyplot state) is imported only when a frame is drawn.
"""

from __future__ import annotations

import numpy as np

from ..scenarios import Scenario

# Residual panels: (title, name prefix, name suffix) of the residuals each panel draws.
PANELS = (
    ("output residuals (measured - forward)", "output.", ":measured-forward"),
    ("input residuals [V]", "input.", "-measured"),
    ("process residuals [N m]", "process.", "-forward"),
)
FRAME_SIZE = (8.0, 4.5)  # in
FRAME_DPI = 80


def render_frame(
    scenario: Scenario,
    history: dict[str, list],
    step_names: tuple[str, ...],
    label: str,
    time: float,
) -> np.ndarray:
    """The frame ``(H, W, 3)`` uint8 of one episode at ``time`` [s]."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    figure = Figure(figsize=FRAME_SIZE, dpi=FRAME_DPI)
    canvas = FigureCanvasAgg(figure)
    grid = figure.add_gridspec(len(PANELS), 2, width_ratios=(1.0, 1.4))
    path_axes = figure.add_subplot(grid[:, 0])
    start = scenario.start_pose[:2]
    waypoints = np.array([start, *scenario.waypoints])
    path_axes.plot(waypoints[:, 0], waypoints[:, 1], "o--", color="0.6", label="waypoints")
    if history["position"]:
        track = np.array(history["position"])
        path_axes.plot(track[:, 0], track[:, 1], color="tab:blue", label="rover")
        path_axes.plot(track[-1, 0], track[-1, 1], "o", color="tab:blue")
    path_axes.set_aspect("equal", adjustable="datalim")
    path_axes.set_xlabel("x [m]")
    path_axes.set_ylabel("y [m]")
    path_axes.set_title(f"t = {time:.2f} s, truth: {label}", fontsize=9)
    path_axes.legend(fontsize=7, loc="best")
    onsets = [f.onset for f in scenario.faults]
    times = np.array(history["time"])
    residuals = np.array(history["residuals"]).reshape(len(times), len(step_names))
    for row, (title, prefix, suffix) in enumerate(PANELS):
        axes = figure.add_subplot(grid[row, 1])
        columns = [
            i
            for i, name in enumerate(step_names)
            if name.startswith(prefix) and name.endswith(suffix)
        ]
        if len(times):
            axes.plot(times, residuals[:, columns], linewidth=0.8)
        for onset in onsets:
            axes.axvline(onset, color="k", linestyle=":", linewidth=0.8)
        axes.set_xlim(0.0, max(scenario.duration, time, 1e-3))
        axes.set_title(title, fontsize=8)
        axes.tick_params(labelsize=7)
        if row < len(PANELS) - 1:
            axes.tick_params(labelbottom=False)
    figure.axes[-1].set_xlabel("time [s]", fontsize=8)
    figure.tight_layout()
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()
