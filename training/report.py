"""The benchmark's ``report.md`` and its plots (matplotlib, PNG beside the report)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from rover_fdir_env.fault_classes import NO_FAULT  # noqa: E402
from rover_fdir_env.plots import save_figure  # noqa: E402
from rover_fdir_env.scenarios import FAULT_SCALES  # noqa: E402
from rover_fdir_env.storage import write_text  # noqa: E402

HEADLINE = (
    "isolation_accuracy",
    "false_alarm_rate",
    "missed_detection_rate",
    "mean_detection_delay_s",
    "mean_isolation_delay_s",
    "classification_accuracy",
)


def _save(figure: plt.Figure, path: Path) -> str:
    return save_figure(figure, path, dpi=110).name


def _fmt(value: Any) -> str:
    if value is None:
        return "–"
    if isinstance(value, float):
        return f"{value:.3f}"
    return str(value)


def plot_confusion(results: dict, out: Path) -> str:
    methods = list(results["methods"])
    figure, axes = plt.subplots(1, len(methods), figsize=(6.5 * len(methods), 6.5))
    for axis, method in zip(np.atleast_1d(axes), methods, strict=True):
        metrics = results["methods"][method]
        matrix = np.array(metrics["confusion_matrix"], dtype=float)
        rows = matrix / np.maximum(matrix.sum(axis=1, keepdims=True), 1.0)
        axis.imshow(rows, cmap="Blues", vmin=0, vmax=1)
        labels = [label.split(".")[-1] for label in metrics["confusion_labels"]]
        axis.set_xticks(range(len(labels)), labels, rotation=90, fontsize=7)
        axis.set_yticks(range(matrix.shape[0]), labels[: matrix.shape[0]], fontsize=7)
        axis.set_xlabel("decision at the end of the episode")
        axis.set_ylabel("true class")
        axis.set_title(f"{method}: isolation accuracy {_fmt(metrics['isolation_accuracy'])}")
    return _save(figure, out / "confusion_matrices.png")


def plot_tradeoff(results: dict, out: Path) -> str:
    figure, axis = plt.subplots(figsize=(7, 4.5))
    for method, curve in results["tradeoff_curves"].items():
        rate = np.array([np.nan if v is None else v for v in curve["false_alarm_rate"]], float)
        delay = np.array(
            [np.nan if v is None else v for v in curve["mean_detection_delay_s"]], float
        )
        (line,) = axis.plot(rate, delay, ".-", label=method)
        point = results["methods"][method]
        if point["mean_detection_delay_s"] is not None:
            axis.plot(
                point["false_alarm_rate"],
                point["mean_detection_delay_s"],
                "o",
                ms=10,
                mfc="none",
                color=line.get_color(),
            )
    axis.axvline(
        results["target_false_alarm_rate"], color="grey", ls=":", label="target (validation)"
    )
    axis.set_xlabel("false-alarm rate [share of test episodes]")
    axis.set_ylabel("mean detection delay [s]")
    axis.set_title(
        "Detection delay against false alarms (threshold sweep on test; o = operating point)"
    )
    axis.grid(alpha=0.3)
    axis.legend()
    return _save(figure, out / "delay_vs_false_alarms.png")


def plot_accuracy_by_ratio(results: dict, out: Path) -> str:
    figure, axis = plt.subplots(figsize=(7, 4.5))
    for method, table in results["accuracy_by_fault_to_noise"].items():
        centres = [
            math.sqrt(max(lo, 0.5) * (hi if hi is not None else 2 * lo))
            for lo, hi in zip(table["bin_low"], table["bin_high"], strict=True)
        ]
        accuracy = [np.nan if a is None else a for a in table["isolation_accuracy"]]
        axis.semilogx(centres, accuracy, "o-", label=method)
    axis.set_xlabel("fault-to-noise ratio (additive faults)")
    axis.set_ylabel("isolation accuracy")
    axis.set_ylim(-0.02, 1.02)
    axis.grid(alpha=0.3, which="both")
    axis.legend()
    return _save(figure, out / "accuracy_vs_fault_to_noise.png")


def plot_examples(tests: dict, outputs: dict, results: dict, out: Path) -> str:
    """The largest additive fault of the first test condition: its residuals, and each method's
    score, threshold and decision."""
    condition = next(iter(tests))
    arrays = tests[condition]
    faulty = [k for k, e in enumerate(arrays.episodes) if e["fault_class"] != NO_FAULT]
    sizes = [
        abs(arrays.episodes[k]["magnitude"]) / FAULT_SCALES[arrays.episodes[k]["fault_mode"]]
        if arrays.episodes[k]["profile"] not in ("gain", "stuck")
        else 0.0
        for k in faulty
    ]
    episode = faulty[int(np.argmax(sizes))] if faulty else 0  # the clearest additive fault
    record = arrays.episodes[episode]
    methods = list(outputs)
    figure, axes = plt.subplots(
        1 + len(methods), 1, figsize=(8, 2.4 * (1 + len(methods))), sharex=True
    )
    residuals = arrays.residuals[episode]
    spread = np.abs(residuals).max(axis=0)
    top = np.argsort(spread)[-4:]
    for index in top:
        axes[0].plot(arrays.time, residuals[:, index], label=arrays.residual_names[index], lw=1)
    axes[0].set_title(
        f"test episode {record['episode']} ({condition}): {record['fault_mode']} "
        f"{record['profile']} {record['magnitude']:.3g} from {record['onset']:.1f} s"
    )
    axes[0].legend(fontsize=6, loc="upper left")
    axes[0].set_ylabel("residual")
    for axis, method in zip(axes[1:], methods, strict=True):
        output = outputs[method][condition]
        axis.plot(arrays.time, output.scores[episode], label="score")
        axis.axhline(
            results["operating_points"][method]["threshold"], color="k", ls=":", label="threshold"
        )
        decisions = output.decisions[episode]
        declared = np.flatnonzero(decisions != NO_FAULT)
        if declared.size:
            t = arrays.time[declared[0]]
            axis.axvline(t, color="r", label=f"decides {decisions[-1].split('.')[-1]}")
        axis.set_ylabel(method)
        axis.legend(fontsize=7, loc="upper left")
    for axis in axes:
        if math.isfinite(record["onset"] or math.nan):
            axis.axvline(record["onset"], color="grey", ls="--")
        axis.grid(alpha=0.3)
    axes[-1].set_xlabel("time [s]")
    return _save(figure, out / "example_episode.png")


def _winner_lines(results: dict) -> list[str]:
    lines = []
    conditions = next(iter(results["conditions"].values())).keys()
    for condition in conditions:
        accuracy = {
            m: results["conditions"][m][condition]["isolation_accuracy"] for m in results["methods"]
        }
        known = {m: a for m, a in accuracy.items() if a is not None}
        if not known:
            continue
        best = max(known.values())
        winners = [m for m, a in known.items() if a == best]
        lines.append(
            f"- **{condition}**: best isolation accuracy {best:.2f} by {', '.join(winners)} "
            f"({'; '.join(f'{m} {a:.2f}' for m, a in known.items())})."
        )
    return lines


def _sample_size_line(results: dict) -> str:
    """How coarse the per-condition figures are."""
    conditions = next(iter(results["conditions"].values()))
    faulty = [m["n_faulty"] for m in conditions.values()]
    episodes = [m["n_episodes"] for m in conditions.values()]
    return (
        f"Each condition holds {min(episodes)}-{max(episodes)} episodes, {min(faulty)}-"
        f"{max(faulty)} of them faulty: one episode moves a condition's accuracy by up to "
        f"{1 / max(min(faulty), 1):.2f}, so read small differences as ties."
    )


def _false_alarm_lines(results: dict) -> list[str]:
    """How far each method's test false-alarm rate moved from the validation target, and where."""
    target = results["target_false_alarm_rate"]
    lines = [f"False alarms on the test episodes, against the {target:.2f} set on validation:", ""]
    for method, metrics in results["methods"].items():
        rates = {c: m["false_alarm_rate"] for c, m in results["conditions"][method].items()}
        worst = max(rates, key=rates.get)
        lines.append(
            f"- {method}: {metrics['false_alarm_rate']:.2f} overall; worst in {worst} "
            f"({rates[worst]:.2f})"
        )
    return lines


def write_report(out: Path, results: dict, tests: dict, outputs: dict) -> Path:
    """Draw the plots and write ``report.md``."""
    figures = {
        "confusion": plot_confusion(results, out),
        "tradeoff": plot_tradeoff(results, out),
        "ratio": plot_accuracy_by_ratio(results, out),
        "example": plot_examples(tests, outputs, results, out),
    }
    methods = list(results["methods"])
    lines = [
        "# rover-fdir benchmark: learned against analytic isolation",
        "",
        f"{results['test_episodes']} held-out test episodes in {len(tests)} conditions; every "
        f"method's threshold was set on validation episodes for a false-alarm rate of at most "
        f"{results['target_false_alarm_rate']:.2f}, never on test faults.",
        "",
        "## All test episodes",
        "",
        "| metric | " + " | ".join(methods) + " |",
        "|---|" + "---|" * len(methods),
    ]
    for key in HEADLINE:
        lines.append(
            f"| {key} | " + " | ".join(_fmt(results["methods"][m][key]) for m in methods) + " |"
        )
    lines += ["", "Operating points (threshold, false-alarm rate on validation):", ""]
    for method, point in results["operating_points"].items():
        lines.append(
            f"- {method}: threshold {_fmt(point['threshold'])}, validation false-alarm "
            f"rate {_fmt(point['validation_false_alarm_rate'])}"
        )
    lines += (
        ["", "## Who wins where", ""] + _winner_lines(results) + ["", *_false_alarm_lines(results)]
    )
    lines += [
        "",
        "## By condition (isolation accuracy / false-alarm rate)",
        "",
        _sample_size_line(results),
        "",
        "| condition | " + " | ".join(methods) + " |",
        "|---|" + "---|" * len(methods),
    ]
    for condition in tests:
        cells = []
        for method in methods:
            metrics = results["conditions"][method][condition]
            cells.append(
                f"{_fmt(metrics['isolation_accuracy'])} / {_fmt(metrics['false_alarm_rate'])}"
            )
        lines.append(f"| {condition} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "## Plots",
        "",
        f"![confusion matrices]({figures['confusion']})",
        "",
        f"![delay against false alarms]({figures['tradeoff']})",
        "",
        f"![accuracy against fault-to-noise ratio]({figures['ratio']})",
        "",
        f"![example episode]({figures['example']})",
        "",
        "## Timing",
        "",
        ", ".join(f"{k} {v} s" for k, v in results["timings_s"].items()),
        "",
    ]
    path = out / "report.md"
    write_text(path, "\n".join(lines) + "\n")
    return path
