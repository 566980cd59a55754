"""A sweep's results: the tables laid out like the paper's (mean +- s.e. over seeds per value),
the best point, Markdown, CSV and a plot (docs/sweeps.md)."""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from d2t2.evaluation.metrics import HEADLINE_METRICS, mean_se
from d2t2.home import atomic_path, atomic_write_text
from d2t2.sweep.spec import Dimension, SweepSpec

#: Extra rows of the results tables, when the trials report them and the file names none.
DEFAULT_REPORT = tuple(m for m in HEADLINE_METRICS if not m.endswith("_se"))


def cell(values: Sequence[float]) -> tuple[float, float, int]:
    """(mean, standard error, n) of one table cell (:func:`d2t2.evaluation.metrics.mean_se`)."""
    return (*mean_se(values), len(values))


def _fmt(mean: float, se: float, n: int) -> str:
    if n == 0:
        return "-"
    if math.isnan(se):
        return f"{mean:.3f} (n=1)"
    return f"{mean:.3f} ± {se:.3f}"


def _label(value: Any) -> str:
    return f"{value:g}" if isinstance(value, float) else str(value)


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, float) or isinstance(b, float):
        try:
            return math.isclose(float(a), float(b), rel_tol=1e-9, abs_tol=1e-12)
        except (TypeError, ValueError):
            return False
    return a == b


@dataclass
class Table:
    """One results table: ``columns`` (values of ``key``) x ``rows`` (metrics or a 2nd key)."""

    title: str
    key: str
    columns: list[Any]
    cells: dict[tuple[str, Any], tuple[float, float, int]]  # (row label, column) -> mean, se, n
    row_labels: list[str]
    reference: dict[Any, tuple[float, float]] = field(default_factory=dict)
    reference_label: str = ""


def _metrics_to_show(spec: SweepSpec, rows: list[dict[str, Any]]) -> list[str]:
    present = {k.removeprefix("m.") for r in rows for k in r if k.startswith("m.")}
    shown = [spec.metric, *[m for m in spec.report if m != spec.metric]]
    if not spec.report:
        shown += [m for m in DEFAULT_REPORT if m != spec.metric and m in present]
    return [m for m in shown if m in present] or [spec.metric]


def build_tables(spec: SweepSpec, rows: list[dict[str, Any]]) -> list[Table]:
    done = [r for r in rows if r["complete"]]
    metrics = _metrics_to_show(spec, rows)
    reference = (spec.reference or {}).get("values", {})
    ref_label = str((spec.reference or {}).get("label", "reference"))
    tables = []

    def factor_table(dim: Dimension, members: Callable[[dict[str, Any]], bool]) -> Table:
        cells = {}
        for value in dim.values:
            group = [r for r in done if members(r) and _same(r[dim.key], value)]
            for m in metrics:
                vals = [r[f"m.{m}"] for r in group if f"m.{m}" in r]
                cells[(m, value)] = cell(vals)
        ref = {}
        for value, ref_cell in (reference.get(dim.key) or {}).items():
            match = [v for v in dim.values if _same(v, value)]
            if match:
                ref[match[0]] = (float(ref_cell[0]), float(ref_cell[1]))
        return Table(
            dim.title or dim.key, dim.key, list(dim.values), cells, metrics, ref, ref_label
        )

    if spec.design == "one-factor":
        for dim in spec.space:
            others = [k for k in spec.keys if k != dim.key]
            tables.append(
                factor_table(
                    dim, lambda r, others=others: all(_same(r[k], spec.centre[k]) for k in others)
                )
            )
        return tables
    discrete = all(d.discrete for d in spec.space)
    if discrete and len(spec.space) == 1:
        return [factor_table(spec.space[0], lambda r: True)]
    if discrete and len(spec.space) == 2:
        row_dim, col_dim = spec.space
        cells = {}
        for rv in row_dim.values:
            for cv in col_dim.values:
                group = [r for r in done if _same(r[row_dim.key], rv) and _same(r[col_dim.key], cv)]
                vals = [r[f"m.{spec.metric}"] for r in group if f"m.{spec.metric}" in r]
                cells[(_label(rv), cv)] = cell(vals)
        title = (
            f"{spec.metric}: {row_dim.title or row_dim.key} (rows) x {col_dim.title or col_dim.key}"
        )
        return [
            Table(
                title, col_dim.key, list(col_dim.values), cells, [_label(v) for v in row_dim.values]
            )
        ]
    # Sampled or many keys: one column per distinct point.
    points: list[dict[str, Any]] = []
    for r in done:
        p = {k: r[k] for k in spec.keys}
        if not any(all(_same(p[k], q[k]) for k in spec.keys) for q in points):
            points.append(p)
    labels = [
        ", ".join(f"{k.rsplit('.', 1)[-1]}={_label(p[k])}" for k in spec.keys) for p in points
    ]
    cells = {}
    for label, p in zip(labels, points, strict=True):
        group = [r for r in done if all(_same(r[k], p[k]) for k in spec.keys)]
        for m in metrics:
            cells[(m, label)] = cell([r[f"m.{m}"] for r in group if f"m.{m}" in r])
    return [Table("points", "point", labels, cells, metrics)]


def best_point(spec: SweepSpec, rows: list[dict[str, Any]]) -> tuple[dict[str, Any], float] | None:
    """The point with the best mean metric over its seeds."""
    groups: dict[str, list[dict[str, Any]]] = {}
    for r in rows:
        if r["complete"] and f"m.{spec.metric}" in r:
            groups.setdefault(json.dumps({k: r[k] for k in spec.keys}, sort_keys=True), []).append(
                r
            )
    if not groups:
        return None
    scored = [
        (json.loads(k), mean_se([r[f"m.{spec.metric}"] for r in g])[0]) for k, g in groups.items()
    ]
    return (max if spec.mode == "max" else min)(scored, key=lambda x: x[1])


def render_markdown(
    spec: SweepSpec, tables: list[Table], rows: list[dict[str, Any]], elapsed: float
) -> str:
    seeds = len(spec.seeds)
    lines = [f"## Sweep `{spec.name}`: {spec.experiment}" + (" (smoke)" if spec.smoke else ""), ""]
    if spec.description:
        lines += [spec.description.strip(), ""]
    finished = sum(r["status"] == "TERMINATED" for r in rows)
    failed = [r for r in rows if r["status"] == "ERROR"]
    lines.append(
        f"Ours: mean ± s.e. over {seeds} seed(s) (s.e. = std, ddof 1, / sqrt(n)); {finished} of "
        f"{max(len(rows), spec.trial_count())} trials finished, {len(failed)} failed; wall time {elapsed / 60:.1f} min."
    )
    lines.append("")
    for table in tables:
        header = ["Metric", *[_label(c) for c in table.columns]]
        lines += [f"### {table.title}", "", "| " + " | ".join(header) + " |"]
        lines.append("| " + " | ".join("---" for _ in header) + " |")
        for label in table.row_labels:
            cells = [
                _fmt(*table.cells.get((label, c), (math.nan, math.nan, 0))) for c in table.columns
            ]
            lines.append(f"| {label} (ours) | " + " | ".join(cells) + " |")
        if table.reference:
            cells = [
                f"{table.reference[c][0]:.2f} ± {table.reference[c][1]:.3g}"
                if c in table.reference
                else "-"
                for c in table.columns
            ]
            lines.append(f"| {table.reference_label} | " + " | ".join(cells) + " |")
        lines.append("")
    best = best_point(spec, rows)
    if best is not None:
        shown = ", ".join(f"{k}={_label(v)}" for k, v in best[0].items())
        lines += [f"Best {spec.metric} ({spec.mode}): {best[1]:.3f} at {shown}.", ""]
    for r in failed:
        point = ", ".join(f"{k}={_label(r[k])}" for k in spec.keys)
        lines.append(f"- trial {r['trial_id']} ({point}, seed {r['seed']}) failed: {r['error']}")
    if failed:
        lines.append("")
    return "\n".join(lines)


def write_results(
    spec: SweepSpec, rows: list[dict[str, Any]], out: Path, elapsed: float
) -> tuple[str, dict[str, Path]]:
    """``results.md``, ``results.csv`` (long form), ``trials.csv`` and ``results.png``."""
    out.mkdir(parents=True, exist_ok=True)
    tables = build_tables(spec, rows)
    markdown = render_markdown(spec, tables, rows, elapsed)
    files = {"results.md": out / "results.md"}
    atomic_write_text(files["results.md"], markdown)
    files["results.csv"] = out / "results.csv"
    with atomic_path(files["results.csv"]) as tmp, tmp.open("w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["table", "key", "value", "row", "mean", "se", "n", "source"])
        for t in tables:
            for (label, column), (mean, se, n) in t.cells.items():
                writer.writerow([t.title, t.key, _label(column), label, mean, se, n, "ours"])
            for column, (mean, se) in t.reference.items():
                writer.writerow(
                    [t.title, t.key, _label(column), spec.metric, mean, se, "", t.reference_label]
                )
    files["trials.csv"] = out / "trials.csv"
    names = sorted({k for r in rows for k in r})
    with atomic_path(files["trials.csv"]) as tmp, tmp.open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=names)
        writer.writeheader()
        writer.writerows(rows)
    files["results.png"] = out / "results.png"
    plot_tables(spec, tables, files["results.png"])
    return markdown, files


def plot_tables(spec: SweepSpec, tables: list[Table], path: Path) -> None:
    # matplotlib only when a report is drawn: loading a sweep does not import it.
    from matplotlib.figure import Figure

    figure = Figure(figsize=(4.2 * len(tables), 3.2), layout="constrained")
    for i, table in enumerate(tables):
        axes = figure.add_subplot(1, len(tables), i + 1)
        x = list(range(len(table.columns)))
        series = [spec.metric] if spec.metric in table.row_labels else table.row_labels
        for label in series:
            cells = [table.cells.get((label, c), (math.nan, math.nan, 0)) for c in table.columns]
            axes.errorbar(
                x,
                [c[0] for c in cells],
                yerr=[0.0 if math.isnan(c[1]) else c[1] for c in cells],
                marker="o",
                capsize=3,
                label=f"{label} (ours)",
            )
        if table.reference:
            ref = [table.reference.get(c, (math.nan, math.nan)) for c in table.columns]
            axes.errorbar(
                x,
                [r[0] for r in ref],
                yerr=[0.0 if math.isnan(r[1]) else r[1] for r in ref],
                marker="s",
                capsize=3,
                linestyle="--",
                label=table.reference_label,
            )
        axes.set_xticks(
            x,
            [_label(c) for c in table.columns],
            fontsize=7,
            rotation=30 if table.key == "point" else 0,
        )
        axes.set_title(table.title, fontsize=9)
        axes.set_ylabel(spec.metric, fontsize=8)
        axes.legend(fontsize=6)
    with atomic_path(path) as tmp:
        figure.savefig(tmp, dpi=110, format="png")


__all__ = ["Table", "best_point", "build_tables", "cell", "render_markdown", "write_results"]
