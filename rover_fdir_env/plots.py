"""Figures: the paper's Figs 8-11 redrawn from runs.  Matplotlib stays out of the hot paths.

Every function returns a :class:`matplotlib.figure.Figure` built without pyplot, so importing
this module changes no global state (a notebook keeps its backend) and figures are not kept alive
by pyplot's registry; :func:`save_figure` writes one as a PNG.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from .plumbing import atomic_path
from .simulation import Run


def save_figure(figure: Figure, path: str | Path, dpi: int = 120) -> Path:
    """Write the figure as a PNG atomically (its layout engine arranges it); returns ``path``."""
    path = Path(path)
    with atomic_path(path) as temporary:
        figure.savefig(temporary, format="png", dpi=dpi)
    return path


def new_figure(width: float, height: float) -> Figure:
    """A pyplot-free figure of ``width`` x ``height`` inches, laid out by the constrained engine
    (titles and labels stay inside the saved image)."""
    return Figure(figsize=(width, height), layout="constrained")


Line = tuple[np.ndarray, str, str]  # values, line style, legend label


def _estimates_and_residuals(
    run: Run,
    estimates: list[Line],
    estimate_label: str,
    what: str,
    residuals: list[Line],
    residual_label: str,
) -> Figure:
    """The paper's two-panel figure: (a) system and estimated signals, (b) fault and residuals."""
    fig = new_figure(7, 5.5)
    top, bottom = fig.subplots(2, 1, sharex=True)
    for values, style, label in estimates:
        top.plot(run.time, values, style, label=label)
    top.set_ylabel(estimate_label)
    top.set_title(f"(a) System and estimated {what}")
    bottom.plot(run.time, run.fault_signal(), label="Fault")
    for values, style, label in residuals:
        bottom.plot(run.time, values, style, label=label)
    bottom.set_ylabel(residual_label)
    bottom.set_xlabel("Time [s]")
    bottom.set_title(f"(b) {run.scenario.faults[0].location.capitalize()} fault and residual")
    for axis in (top, bottom):
        axis.legend(loc="best")
        axis.grid(alpha=0.3)
    return fig


def figure_8(run: Run) -> Figure:
    """Output fault in accel_x: (a) measured vs model output, (b) fault vs residual."""
    return _estimates_and_residuals(
        run,
        [
            (run.estimate("measured", "accel_x"), "-", "System"),
            (run.estimate("forward", "accel_x"), "--", "Model"),
        ],
        "a_x [m/s²]",
        "outputs",
        [(run.residual("output.accel_x:measured-forward"), "--", "Residual")],
        "f_ax, r_ax [m/s²]",
    )


def figure_9(run: Run) -> Figure:
    """Input fault in the left voltage: the fault and the forward-model output residuals."""
    fig = new_figure(10, 6)
    axes = fig.subplots(2, 2, sharex=True)
    axes[0, 0].plot(run.time, run.fault_signal())
    axes[0, 0].set_ylabel("f_Vl [V]")
    axes[0, 0].set_title("(a) Input fault in the left voltage")
    for channel in ("accel_x", "accel_y"):
        axes[0, 1].plot(
            run.time, run.residual(f"output.{channel}:measured-forward"), label=f"r_{channel}"
        )
    axes[0, 1].set_ylabel("r_ax, r_ay [m/s²]")
    axes[0, 1].set_title("(b) Accelerometer residuals")
    axes[1, 0].plot(run.time, run.residual("output.gyro_z:measured-forward"))
    axes[1, 0].set_ylabel("r_gz [rad/s]")
    axes[1, 0].set_title("(c) Yaw-rate residual")
    for motor in range(1, 5):
        axes[1, 1].plot(
            run.time, run.residual(f"output.encoder_{motor}:measured-forward"), label=f"r_e{motor}"
        )
    axes[1, 1].set_ylabel("r_e [rad/s]")
    axes[1, 1].set_title("(d) Encoder residuals (motors clockwise from rear-left)")
    for axis in axes.ravel():
        axis.grid(alpha=0.3)
        if axis.get_legend_handles_labels()[0]:
            axis.legend(loc="best")
    for axis in axes[1]:
        axis.set_xlabel("Time [s]")
    return fig


def figure_10(run: Run) -> Figure:
    """Input fault: (a) measured vs InvSim voltages, (b) fault vs InvSim input residuals."""
    return _estimates_and_residuals(
        run,
        [
            (run.estimate("measured", "voltage_left"), "-", "System"),
            (run.estimate("invsim_imu", "voltage_left"), "--", "InvSim (IMU)"),
            (run.estimate("invsim_encoder", "voltage_left"), ":", "InvSim (Encoder)"),
        ],
        "V_l [V]",
        "inputs",
        [
            (run.residual("input.voltage_left:invsim_imu-measured"), "--", "Residual (IMU)"),
            (run.residual("input.voltage_left:invsim_encoder-measured"), ":", "Residual (Encoder)"),
        ],
        "f_Vl, r_Vl [V]",
    )


def figure_11(run: Run) -> Figure:
    """Process fault in the left torques: (a) torque estimates, (b) fault vs process residuals."""
    return _estimates_and_residuals(
        run,
        [
            (run.estimate("forward", "torque_1"), "-", "Forward sim"),
            (run.estimate("invsim_imu", "torque_1"), "--", "InvSim (IMU)"),
            (run.estimate("invsim_encoder", "torque_1"), ":", "InvSim (Encoder)"),
        ],
        "τ_1 = τ_2 [N m]",
        "process variables",
        [
            (run.residual("process.torque_1:invsim_imu-forward"), "--", "Residual torque_1 (IMU)"),
            (run.residual("process.torque_2:invsim_imu-forward"), "-.", "Residual torque_2 (IMU)"),
            (run.residual("process.torque_1:invsim_encoder-forward"), ":", "Residual (Encoder)"),
        ],
        "f_τ, r_τ [N m]",
    )


def paper_figures(runs: dict[str, Run], out_dir: str | Path) -> list[Path]:
    """Draw Figs 8-11 from the paper-case runs into ``out_dir``; returns the files."""
    out = Path(out_dir)
    return [
        save_figure(figure_8(runs["case1"]), out / "fig08_output_fault.png"),
        save_figure(figure_9(runs["case2"]), out / "fig09_input_fault_output_residuals.png"),
        save_figure(figure_10(runs["case2"]), out / "fig10_input_residuals.png"),
        save_figure(figure_11(runs["case3"]), out / "fig11_process_residuals.png"),
    ]
