"""The benchmark's ``report.md`` and its plots (matplotlib, PNG beside the report)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure
from sklearn.metrics import ConfusionMatrixDisplay

from classifiers.signatures import isolability_classes, structural_signature
from rover_fdir_env.fault_classes import NO_FAULT
from rover_fdir_env.plots import new_figure, save_figure
from rover_fdir_env.plumbing import write_text
from rover_fdir_env.residuals import residual_unit
from rover_fdir_env.scenarios import FAULT_SCALES
from rover_fdir_env.structure import load_equivalent_classes
from training.metrics import wilson_interval

HEADLINE = (
    "isolation_accuracy",
    "false_alarms_per_hour",
    "false_alarm_rate",
    "missed_detection_rate",
    "mean_detection_delay_s",
    "mean_isolation_delay_s",
    "classification_accuracy",
)
"""Rows of the report's main table; a figure with an interval shows it as ``x [low, high]``."""


def _save(figure: Figure, path: Path) -> str:
    return save_figure(figure, path, dpi=110).name


def _fmt(value: Any) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "–"
    if isinstance(value, float):
        return f"{value:.3f}"
    return str(value)


def _with_interval(metrics: dict, key: str) -> str:
    """A figure and, where the metrics hold one, its 95 % interval."""
    interval = metrics.get(f"{key}_ci95")
    if metrics.get(key) is None or not interval:
        return _fmt(metrics.get(key))
    return f"{_fmt(metrics[key])} [{interval[0]:.2f}, {interval[1]:.2f}]"


CONFUSION_COLUMNS = 3
"""Confusion matrices per row of the figure: readable at the report's page width."""


def confusion_figure(results: dict) -> Figure:
    """One confusion matrix per method with the episode count in every non-empty cell, three to
    a row."""
    methods = list(results["methods"])
    columns = min(CONFUSION_COLUMNS, len(methods))
    rows = -(-len(methods) // columns)
    figure = new_figure(8.5 * columns, 10.0 * rows)
    axes = np.atleast_1d(figure.subplots(rows, columns)).ravel()
    for axis in axes[len(methods) :]:
        axis.set_visible(False)
    for axis, method in zip(axes, methods, strict=False):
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
    """Mean detection delay against false alarms per hour, thresholds swept on the test set; the
    legend gives each method's missed share at its operating point (a delay averages only the
    detected faults, so a low-alarm point that misses many looks quicker than it is)."""
    figure = new_figure(7.5, 5)
    axis = figure.subplots()
    for method, curve in results["tradeoff_curves"].items():
        rate = np.array([np.nan if v is None else v for v in curve["false_alarms_per_hour"]])
        delay = np.array([np.nan if v is None else v for v in curve["mean_detection_delay_s"]])
        point = results["methods"][method]
        missed = point["missed_detection_rate"]
        label = method if missed is None else f"{method} (o: {missed:.0%} missed)"
        (line,) = axis.plot(np.maximum(rate, 0.01), delay, ".-", label=label)
        if None not in (point["mean_detection_delay_s"], point["false_alarms_per_hour"]):
            axis.plot(
                max(point["false_alarms_per_hour"], 0.01),
                point["mean_detection_delay_s"],
                "o",
                ms=10,
                mfc="none",
                color=line.get_color(),
            )
    target = results["operating_point"]["target_false_alarms_per_hour"]
    axis.axvline(target, color="grey", ls=":", label="target (matched on validation)")
    axis.set_xscale("log")
    axis.set_xlabel("false alarms per hour of fault-free test driving (0 drawn at 0.01)")
    axis.set_ylabel("mean detection delay [s]")
    axis.set_title(
        "Detection delay against false alarms\n(threshold swept on test; o = operating point)"
    )
    axis.grid(alpha=0.3, which="both")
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
    axis.set_xlabel(
        "fault-to-noise ratio (additive faults; each point at its bin's geometric centre)"
    )
    axis.set_ylabel("isolation accuracy (95 % Wilson interval)")
    axis.set_title("Isolation accuracy by fault size over the channel's noise")
    axis.set_ylim(-0.02, 1.02)
    axis.grid(alpha=0.3, which="both")
    axis.legend(loc="lower right")
    return figure


def example_figure(tests: dict, methods: dict) -> Figure:
    """The largest step fault (in units of its channel's ``FAULT_SCALES``) of the first test
    condition: the residuals that respond most to it, and each method's score, threshold and
    decision."""
    condition = next(iter(tests))
    arrays = tests[condition]
    faulty = [k for k, e in enumerate(arrays.episodes) if e["fault_class"] != NO_FAULT]
    steps = [k for k in faulty if arrays.episodes[k]["profile"] == "step"]
    sizes = [  # a ramp's full size comes only at its end, and a slow one is buried (visibility)
        abs(arrays.episodes[k]["magnitude"]) / FAULT_SCALES[arrays.episodes[k]["fault_mode"]]
        for k in steps
    ]
    episode = steps[int(np.argmax(sizes))] if steps else (faulty[0] if faulty else 0)
    record = arrays.episodes[episode]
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
    for axis, (method, result) in zip(axes[1:], methods.items(), strict=True):
        threshold = result.point.threshold
        score = np.asarray(result.outputs[condition].score[episode], dtype=float)
        ceiling = 5.0 * abs(threshold) if threshold else np.inf
        clipped = bool(np.any(score > ceiling))
        label = "score (clipped at 5 x threshold)" if clipped else "score"
        axis.plot(arrays.time, np.minimum(score, ceiling), label=label)
        axis.axhline(threshold, color="k", ls=":", label="threshold")
        decisions = result.decisions[condition][episode]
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
    for condition, by_method in results["conditions"].items():
        known = {m: v for m, v in by_method.items() if v["isolation_accuracy"] is not None}
        if not known:
            continue
        best = max(v["isolation_accuracy"] for v in known.values())
        winners = [m for m, v in known.items() if v["isolation_accuracy"] == best]
        each = "; ".join(f"{m} {v['isolation_accuracy']:.2f}" for m, v in known.items())
        lines.append(
            f"- **{condition}**: best isolation accuracy {best:.2f} by {', '.join(winners)} "
            f"({each})."
        )
    return lines


def _sample_size_line(results: dict) -> str:
    """How coarse the per-condition figures are."""
    faulty = [next(iter(c.values()))["n_faulty"] for c in results["conditions"].values()]
    episodes = [next(iter(c.values()))["n_episodes"] for c in results["conditions"].values()]
    hours = [
        round(next(iter(c.values()))["fault_free_hours"], 2) for c in results["conditions"].values()
    ]
    low, high = f"{min(hours):.2f}", f"{max(hours):.2f}"
    hours_text = low if low == high else f"{low}-{high}"
    return (
        f"Each condition holds {_span(episodes)} episodes, {_span(faulty)} of them faulty, and "
        f"{hours_text} h of fault-free driving; brackets are 95 % intervals "
        "(Wilson; exact Poisson for alarms per hour): read overlapping ones as ties."
    )


def _delay_cell(metrics: dict) -> str:
    """Median and 95th percentile of the detection delay and how many episodes have one (the
    detected faulty episodes whose diagnoser was quiet at the onset)."""
    n = metrics["n_faulty"] - metrics["n_missed_detections"] - metrics["n_delay_undefined"]
    median, p95 = metrics["median_detection_delay_s"], metrics["p95_detection_delay_s"]
    return f"{_fmt(median)}; {_fmt(p95)} (n={n})"


def _span(counts: list[int]) -> str:
    """``"350"`` when every count is 350, else ``"low-high"``."""
    return f"{min(counts)}" if min(counts) == max(counts) else f"{min(counts)}-{max(counts)}"


def _alarms_per_hour(rate: float) -> str:
    """``"1 false alarm per hour"``, ``"0.5 false alarms per hour"``."""
    return f"{rate:g} false alarm{'' if rate == 1 else 's'} per hour"


def _false_alarm_lines(results: dict) -> list[str]:
    """Alarms per hour measured on the test driving against the target set on validation."""
    point = results["operating_point"]
    target = point["target_false_alarms_per_hour"]
    lines = [
        f"Every threshold was matched to {_alarms_per_hour(target)} on "
        f"{point['validation_hours']:.1f} h of fault-free validation driving.  Measured on the "
        "test set:",
        "",
    ]
    for method, metrics in results["methods"].items():
        rates = {
            c: v[method]["false_alarms_per_hour"]
            for c, v in results["conditions"].items()
            if v[method]["false_alarms_per_hour"] is not None
        }
        worst = max(rates, key=rates.get) if rates else None
        on_validation = point["methods"][method]["validation_false_alarms_per_hour"]
        lines.append(
            f"- {method}: {_with_interval(metrics, 'false_alarms_per_hour')} per hour over "
            f"{metrics['fault_free_hours']:.1f} h (validation {on_validation:.2f})"
            + (f"; worst in {worst} ({rates[worst]:.2f})" if worst else "")
        )
    return lines


def _trip_lines(results: dict) -> list[str]:
    """The analytic baseline's trip levels beside the smallest fault each residual must catch."""
    rows = results["methods"].get("analytic", {}).get("trip_levels")
    if not rows:
        return []
    threshold = results["operating_point"]["methods"]["analytic"]["threshold"]
    lines = [
        "## Analytic trip levels against the faults they must catch",
        "",
        "Each residual's trip level is the sustained step of its deviation (in the residual's "
        "unit) that trips it within the test's window at score 1; the operating threshold on "
        f"that score is {threshold:.3g}, which scales it.  Ratio = trip level / the smallest "
        "training step fault of its column: below 1 the residual trips on that fault.",
        "",
        "| residual | unit | trip level | smallest fault of its column | ratio |",
        "|---|---|---|---|---|",
    ]
    for row in rows:
        smallest = row.get("smallest_fault")
        ratio = None if not smallest else row["trip_level"] / smallest
        lines.append(
            f"| {row['name']} | {residual_unit(row['name'])} | {_significant(row['trip_level'])} "
            f"| {_significant(smallest)} | {_significant(ratio)} |"
        )
    return ["", *lines]


def _significant(value: float | None) -> str:
    """Three significant digits (a trip level may be 2e-9 beside one of 0.5)."""
    return "–" if value is None or not math.isfinite(value) else f"{value:.3g}"


def _visibility_lines(results: dict) -> list[str]:
    """The buried share of the test faults, its worst classes, and what it bounds."""
    summary = results["visibility"]
    if not summary["n_faulty"]:
        return ["No faulty test episode."]
    low, high = summary["response_window_s"]
    worst = sorted(summary["buried_share_by_class"].items(), key=lambda item: -item[1])[:5]
    listed = ", ".join(f"{label} {share:.0%}" for label, share in worst if share > 0)
    return [
        f"{summary['n_buried']} of {summary['n_faulty']} test faults "
        f"({summary['buried_share']:.1%}) are buried: no residual's mean response from "
        f"{low:g} to {high:g} s after the onset, against the episode's fault-free twin, reaches "
        f"{summary['visible_ratio']:g} nominal spreads (`training/visibility.py`).  No method "
        "can be expected to isolate them, so they bound every accuracy above; the table's "
        "'visible faults' row scores the others." + (f"  Most buried: {listed}." if listed else "")
    ]


def class_accuracy(metrics: dict) -> dict[str, tuple[float | None, int]]:
    """Isolation accuracy and episode count per true fault class, from a confusion matrix (the
    diagonal over the row: an episode is isolated when its final decision is its class)."""
    labels = metrics["confusion_labels"]
    out = {}
    for row, label in zip(metrics["confusion_matrix"], labels, strict=False):
        if label == NO_FAULT:
            continue
        n = int(sum(row))
        out[label] = (row[labels.index(label)] / n if n else None, n)
    return out


def _ambiguity(residual_names: tuple[str, ...]) -> dict[str, str]:
    """Why a class may be physically ambiguous in this residual suite: it shares its
    structural signature with another class, no residual can see it, or an external load acts
    on the rover exactly as it does (:func:`~rover_fdir_env.structure.load_equivalent_classes`)."""
    signature = structural_signature(residual_names).merged()
    notes = {}
    for group in isolability_classes(signature, exoneration=True):
        if len(group) > 1:
            for mode in group:
                others = ", ".join(m for m in group if m != mode)
                notes[mode] = f"same structural signature as {others}"
    for mode in signature.fault_modes:
        if not signature.column(mode).any():
            notes[mode] = "no residual is structurally sensitive to it"
    for mode in load_equivalent_classes():
        load = "acts on the body as an external load does: told from a load by its onset only"
        notes[mode] = f"{notes[mode]}; {load}" if mode in notes else load
    return notes


def _class_lines(results: dict, residual_names: tuple[str, ...]) -> list[str]:
    """Per-class isolation accuracy of every method, and each condition's weakest classes for
    its best method with the isolability analysis beside them."""
    names = list(results["methods"])
    per_method = {m: class_accuracy(results["methods"][m]) for m in names}
    notes = _ambiguity(residual_names)
    lines = [
        "## By fault class (isolation accuracy, all test episodes)",
        "",
        "| class | n | " + " | ".join(names) + " | isolability |",
        "|---|---|" + "---|" * len(names) + "---|",
    ]
    for label, (_, n) in per_method[names[0]].items():
        cells = " | ".join(_fmt(per_method[m][label][0]) for m in names)
        lines.append(f"| {label} | {n} | {cells} | {notes.get(label, '')} |")
    held_back = []
    for condition, by_method in results["conditions"].items():
        known = {m: v for m, v in by_method.items() if v["isolation_accuracy"] is not None}
        if not known:
            continue
        best = max(known, key=lambda m: known[m]["isolation_accuracy"])
        if known[best]["isolation_accuracy"] >= 0.75:
            continue
        worst = sorted(
            ((a, label, n) for label, (a, n) in class_accuracy(known[best]).items() if n),
            key=lambda item: item[0],
        )[:4]
        listed = "; ".join(
            f"{label} {a:.2f} of {n}" + (f" ({notes[label]})" if label in notes else "")
            for a, label, n in worst
        )
        shown = known[best]
        visible = ""
        if shown.get("n_visible") is not None and shown["n_faulty"]:
            visible = f"; {1 - shown['n_visible'] / shown['n_faulty']:.0%} of its faults are buried"
            if shown["n_visible"]:
                score = shown["visible_isolation_accuracy"]
                visible += f", and on the visible ones {best} scores {score:.2f}"
        held_back.append(
            f"- **{condition}** ({best} {shown['isolation_accuracy']:.2f}): {listed}{visible}"
        )
    lines += [
        "",
        "Conditions below 0.75 for their best method, and the classes that hold them back:"
        if held_back
        else "Every condition reaches 0.75 for its best method.",
        "",
        *held_back,
    ]
    return ["", *lines]


def write_report(out: Path, results: dict, tests: dict, methods: dict) -> Path:
    """Draw the plots and write ``report.md`` (``methods``: name to the benchmark's
    ``MethodResult``, for the example episode)."""
    figures = {
        "confusion": _save(confusion_figure(results), out / "confusion_matrices.png"),
        "tradeoff": _save(tradeoff_figure(results), out / "delay_vs_false_alarms.png"),
        "ratio": _save(accuracy_by_ratio_figure(results), out / "accuracy_vs_fault_to_noise.png"),
        "example": _save(example_figure(tests, methods), out / "example_episode.png"),
    }
    names = list(results["methods"])
    split = results["operating_point"]["split"]
    lines = [
        "# rover-fdir benchmark: learned against analytic isolation",
        "",
        f"{results['test_episodes']} held-out test episodes ({results['n_faulty']} faulty) in "
        f"{len(tests)} conditions of the split {split['name']} v{split['version']} (fingerprint "
        f"`{split['fingerprint']}`).  Every method's threshold was set on validation driving for "
        f"{_alarms_per_hour(results['operating_point']['target_false_alarms_per_hour'])}, "
        "never on test faults.  Brackets: 95 % intervals (Wilson for shares, exact "
        "Poisson for alarms per hour).",
        "",
        "## All test episodes",
        "",
        "| metric | " + " | ".join(names) + " |",
        "|---|" + "---|" * len(names),
    ]
    for key in HEADLINE:
        lines.append(
            f"| {key} | "
            + " | ".join(_with_interval(results["methods"][m], key) for m in names)
            + " |"
        )
    lines.append(
        "| detection delay [s]: median; p95 (n episodes with a delay) | "
        + " | ".join(_delay_cell(results["methods"][m]) for m in names)
        + " |"
    )
    lines.append(
        "| isolation_accuracy, visible faults | "
        + " | ".join(
            f"{_with_interval(results['methods'][m], 'visible_isolation_accuracy')} "
            f"(n={results['methods'][m]['n_visible']})"
            for m in names
        )
        + " |"
    )
    lines.append(
        "| magnitude of the input and process steps isolated: median relative error; share "
        "within 10 % | "
        + " | ".join(
            _fmt(results["methods"][m]["magnitude"]["median_relative_error"])
            + "; "
            + _with_interval(results["methods"][m]["magnitude"], "within_10_percent")
            + f" (n={results['methods'][m]['magnitude']['n_estimated']})"
            for m in names
        )
        + " |"
    )
    lines += [
        "",
        "`false_alarm_rate` is the share of *all* test episodes with an alarm while no fault "
        "acts (a faulty episode before its onset counts); `false_alarms_per_hour` counts alarm "
        "onsets per hour of that fault-free driving; the delays are from the onset, over the "
        "episodes detected (or isolated) whose diagnoser was quiet at the onset "
        "(`training/metrics.py`).",
    ]
    lines += ["", "## Faults the residuals show", "", *_visibility_lines(results)]
    lines += ["", "## False alarms", "", *_false_alarm_lines(results)]
    lines += ["", "## Who wins where", "", *_winner_lines(results)]
    lines += [
        "",
        "## By condition (isolation accuracy [95 % interval] / false alarms per hour)",
        "",
        _sample_size_line(results),
        "",
        "| condition | " + " | ".join(names) + " |",
        "|---|" + "---|" * len(names),
    ]
    for condition, by_method in results["conditions"].items():
        cells = [
            f"{_with_interval(by_method[m], 'isolation_accuracy')} / "
            f"{_with_interval(by_method[m], 'false_alarms_per_hour')}"
            for m in names
        ]
        lines.append(f"| {condition} | " + " | ".join(cells) + " |")
    lines += _class_lines(results, next(iter(tests.values())).residual_names)
    lines += _trip_lines(results)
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
