"""The benchmark's ``report.md`` and its plots (matplotlib, PNG beside the report)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure
from scipy.stats import binomtest
from sklearn.metrics import ConfusionMatrixDisplay

from rover_fdir_env.fault_classes import NO_FAULT
from rover_fdir_env.plots import new_figure, save_figure
from rover_fdir_env.scenarios import FAULT_SCALES
from rover_fdir_env.storage import write_text

HEADLINE = (
    "isolation_accuracy",
    "false_alarm_rate",
    "missed_detection_rate",
    "mean_detection_delay_s",
    "mean_isolation_delay_s",
    "classification_accuracy",
)


def _save(figure: Figure, path: Path) -> str:
    return save_figure(figure, path, dpi=110).name


def _fmt(value: Any) -> str:
    if value is None:
        return "–"
    if isinstance(value, float):
        return f"{value:.3f}"
    return str(value)


def wilson_interval(successes: int, trials: int) -> tuple[float, float]:
    """95 % Wilson score interval of a proportion (``(nan, nan)`` without trials)."""
    if trials == 0:
        return math.nan, math.nan
    interval = binomtest(int(successes), int(trials)).proportion_ci(0.95, method="wilson")
    return float(interval.low), float(interval.high)


def confusion_figure(results: dict) -> Figure:
    """One confusion matrix per method with the episode count in every non-empty cell."""
    methods = list(results["methods"])
    figure = new_figure(8.5 * len(methods), 10.0)
    for axis, method in zip(np.atleast_1d(figure.subplots(1, len(methods))), methods, strict=True):
        metrics = results["methods"][method]
        counts = np.array(metrics["confusion_matrix"], dtype=int)
        labels = [label.split(".")[-1] for label in metrics["confusion_labels"]]
        square = np.zeros((len(labels), len(labels)), dtype=int)  # no episode is truly unknown
        square[: counts.shape[0], : counts.shape[1]] = counts
        display = ConfusionMatrixDisplay(square, display_labels=labels)
        display.plot(
            ax=axis, cmap="Blues", colorbar=False, values_format="d", text_kw={"fontsize": 8}
        )
        for text, count in zip(display.text_.ravel(), square.ravel(), strict=True):
            if count == 0:
                text.set_text("")
        axis.tick_params(axis="x", labelrotation=90, labelsize=8)
        axis.tick_params(axis="y", labelsize=8)
        axis.set_xlabel("decision at the end of the episode")
        axis.set_ylabel("true class")
        axis.set_title(
            f"{method}: isolation accuracy {_fmt(metrics['isolation_accuracy'])} "
            f"({counts.sum()} episodes)"
        )
    return figure


def tradeoff_figure(results: dict) -> Figure:
    """Mean detection delay against the false-alarm rate, thresholds swept on the test set."""
    figure = new_figure(7.5, 5)
    axis = figure.subplots()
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
        "Detection delay against false alarms\n(threshold swept on test; o = operating point)"
    )
    axis.grid(alpha=0.3)
    axis.legend()
    return figure


def accuracy_by_ratio_figure(results: dict) -> Figure:
    """Isolation accuracy per fault-to-noise bin, with its 95 % Wilson interval and count."""
    figure = new_figure(7.5, 5)
    axis = figure.subplots()
    tables = results["accuracy_by_fault_to_noise"]
    for offset, (method, table) in zip(
        np.linspace(-0.06, 0.06, max(len(tables), 1)), tables.items(), strict=False
    ):
        centres, accuracy, low, high, counts = [], [], [], [], []
        for lo, hi, n, a in zip(
            table["bin_low"],
            table["bin_high"],
            table["episodes"],
            table["isolation_accuracy"],
            strict=True,
        ):
            if not n or a is None:
                continue
            centres.append(math.sqrt(max(lo, 0.5) * (hi if hi is not None else 2 * lo)))
            accuracy.append(a)
            interval = wilson_interval(round(a * n), n)
            low.append(a - interval[0])
            high.append(interval[1] - a)
            counts.append(n)
        x = np.array(centres) * 10**offset  # methods side by side on the log axis
        bars = axis.errorbar(x, accuracy, yerr=[low, high], fmt="o-", capsize=3, label=method)
        if offset == 0.06 or len(tables) == 1:  # counts once: every method has the same bins
            for xi, yi, n in zip(x, accuracy, counts, strict=True):
                axis.annotate(
                    f"n={n}",
                    (xi, yi),
                    textcoords="offset points",
                    xytext=(6, -12),
                    fontsize=8,
                    color=bars.lines[0].get_color(),
                )
    axis.set_xscale("log")
    axis.set_xlabel("fault-to-noise ratio (additive faults)")
    axis.set_ylabel("isolation accuracy (95 % Wilson interval)")
    axis.set_ylim(-0.02, 1.02)
    axis.grid(alpha=0.3, which="both")
    axis.legend(loc="lower right")
    return figure


def example_figure(tests: dict, outputs: dict, results: dict) -> Figure:
    """The largest additive fault of the first test condition: the residuals that respond most
    to it, and each method's score, threshold and decision."""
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
    figure = new_figure(9, 2.6 * (1 + len(methods)))
    axes = figure.subplots(1 + len(methods), 1, sharex=True)
    residuals = arrays.residuals[episode]
    onset = record["onset"] if math.isfinite(record["onset"] or math.nan) else None
    before = arrays.time < (onset if onset is not None else arrays.time[len(arrays.time) // 2])
    change = np.abs(residuals[~before].mean(0) - residuals[before].mean(0))
    response = change / (residuals[before].std(0) + 1e-12)
    for index in np.argsort(response)[-4:]:  # the residuals the fault moves most
        axes[0].plot(arrays.time, residuals[:, index], label=arrays.residual_names[index], lw=1)
    axes[0].set_title(
        f"test episode {record['episode']} ({condition}): {record['fault_mode']} "
        f"{record['profile']} {record['magnitude']:.3g} {record.get('magnitude_unit', '')} "
        f"from {record['onset']:.1f} s"
    )
    axes[0].legend(fontsize=8, loc="best")
    axes[0].set_ylabel("residual (own unit)")
    for axis, method in zip(axes[1:], methods, strict=True):
        output = outputs[method][condition]
        threshold = results["operating_points"][method]["threshold"]
        score = np.asarray(output.scores[episode], dtype=float)
        ceiling = 5.0 * abs(threshold) if threshold else np.inf
        clipped = bool(np.any(score > ceiling))
        label = "score (clipped at 5 x threshold)" if clipped else "score"
        axis.plot(arrays.time, np.minimum(score, ceiling), label=label)
        axis.axhline(threshold, color="k", ls=":", label="threshold")
        decisions = output.decisions[episode]
        declared = np.flatnonzero(decisions != NO_FAULT)
        if declared.size:
            t = arrays.time[declared[0]]
            axis.axvline(t, color="r", label=f"decides {decisions[-1].split('.')[-1]}")
        axis.set_ylabel(f"{method} score")
        axis.legend(fontsize=8, loc="best")
    for axis in axes:
        if onset is not None:
            axis.axvline(onset, color="grey", ls="--")
        axis.grid(alpha=0.3)
    axes[-1].set_xlabel("time [s]")
    return figure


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
        "confusion": _save(confusion_figure(results), out / "confusion_matrices.png"),
        "tradeoff": _save(tradeoff_figure(results), out / "delay_vs_false_alarms.png"),
        "ratio": _save(accuracy_by_ratio_figure(results), out / "accuracy_vs_fault_to_noise.png"),
        "example": _save(example_figure(tests, outputs, results), out / "example_episode.png"),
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
