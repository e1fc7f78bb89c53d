"""The run's metrics: one JSON line per epoch (metrics.jsonl, the record), the same rows as CSV
(metrics.csv, for spreadsheets) and the curves as PNG (losses.png, metrics.png).

Row keys are flat: ``epoch`` (1-based), ``epochs_done`` (fractional, the plots' x axis),
``step``, ``time_s`` (wall seconds of the epoch in this session: a resumed epoch counts from the
resume), ``lr``, ``loss/<term>``, ``grad_norm``, ``weight/<task>``, ``log_var/<task>``
(uncertainty weighting), ``val/<metric>``, ``score``, ``best_metric``. A row with ``partial:
true`` is an epoch cut short by max_iters; resuming replaces it with the full epoch.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # files only: no display on a training server
import matplotlib.pyplot as plt  # noqa: E402

JSONL_NAME = "metrics.jsonl"
CSV_NAME = "metrics.csv"
LOSS_PLOT = "losses.png"
METRIC_PLOT = "metrics.png"


class MetricsLog:
    """Epoch rows under ``run_dir``. The complete epochs already logged up to ``keep_epochs`` (the
    epochs a resumed checkpoint has done) are kept, the rest dropped: a new run starts an empty
    log, a resumed one redoes the interrupted epoch's row."""

    def __init__(self, run_dir: str | Path, keep_epochs: int = 0) -> None:
        self.run_dir = Path(run_dir)
        self.jsonl_path = self.run_dir / JSONL_NAME
        self.csv_path = self.run_dir / CSV_NAME
        self.rows: list[dict[str, Any]] = []
        if keep_epochs and self.jsonl_path.is_file():
            self.rows = [
                row for row in read_rows(self.jsonl_path) if row["epoch"] <= keep_epochs and not row.get("partial")
            ]
        self._rewrite()

    def append(self, row: dict[str, Any]) -> None:
        """NaN and infinities (a metric with nothing to measure, a skipped fp16 step) become null."""
        row = {key: None if isinstance(value, float) and not math.isfinite(value) else value for key, value in row.items()}
        self.rows.append(row)
        with self.jsonl_path.open("a", encoding="utf-8") as file:
            file.write(json.dumps(row, allow_nan=False) + "\n")
        self._write_csv()

    def _rewrite(self) -> None:
        self.jsonl_path.write_text("".join(json.dumps(row) + "\n" for row in self.rows), encoding="utf-8")
        self._write_csv()

    def _write_csv(self) -> None:
        """The whole table again: a new key (validation starts at epoch k) adds a column."""
        columns: list[str] = []
        for row in self.rows:
            columns += [key for key in row if key not in columns]
        with self.csv_path.open("w", newline="", encoding="utf-8") as file:
            writer = csv.DictWriter(file, fieldnames=columns)
            writer.writeheader()
            writer.writerows(self.rows)

    def plot(self) -> tuple[Path, Path]:
        return plot_curves(self.rows, self.run_dir)


def read_rows(path: Path) -> list[dict[str, Any]]:
    """The rows of a metrics.jsonl; a torn last line (a run killed mid-write) is dropped."""
    rows = []
    lines = path.read_text(encoding="utf-8").splitlines()
    for number, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except json.JSONDecodeError as error:
            if number == len(lines):
                break
            raise ValueError(f"{path}, line {number}: not JSON ({error}); delete the line to resume") from None
        if not isinstance(row, dict) or not isinstance(row.get("epoch"), int):
            raise ValueError(f"{path}, line {number}: a metrics row needs an integer 'epoch'")
        rows.append(row)
    return rows


def _series(rows: list[dict[str, Any]], prefix: str) -> dict[str, tuple[list[float], list[float]]]:
    """key -> (epochs, values) for every numeric key starting with ``prefix``."""
    series: dict[str, tuple[list[float], list[float]]] = {}
    for row in rows:
        position = row["epochs_done"]
        for key, value in row.items():
            if key.startswith(prefix) and isinstance(value, (int, float)) and math.isfinite(value):
                xs, ys = series.setdefault(key, ([], []))
                xs.append(position)
                ys.append(float(value))
    return series


def _draw(axis: Any, series: dict[str, tuple[list[float], list[float]]], title: str, log_scale: bool = False) -> None:
    axis.set_title(title)
    axis.set_xlabel("epochs done")
    if not series:
        axis.text(0.5, 0.5, "nothing logged yet", ha="center", va="center", transform=axis.transAxes)
        return
    for key, (xs, ys) in sorted(series.items()):
        axis.plot(xs, ys, marker="o", markersize=3, label=key.split("/", 1)[-1])
    if log_scale and all(y > 0 for _, ys in series.values() for y in ys):
        axis.set_yscale("log")
    axis.grid(alpha=0.3)
    axis.legend(fontsize="small")


def plot_curves(rows: list[dict[str, Any]], out_dir: Path) -> tuple[Path, Path]:
    """losses.png (loss terms, task weights or log-variances, learning rate) and metrics.png
    (validation metrics and the best-checkpoint score)."""
    figure, axes = plt.subplots(1, 3, figsize=(15, 4))
    figure.subplots_adjust(left=0.05, right=0.98, wspace=0.25)
    _draw(axes[0], _series(rows, "loss/"), "training loss (epoch mean)", log_scale=True)
    weighting = _series(rows, "log_var/") or _series(rows, "weight/")
    _draw(axes[1], weighting, "log-variances" if _series(rows, "log_var/") else "task weights")
    _draw(axes[2], _series(rows, "lr"), "learning rate (end of epoch)")
    loss_path = out_dir / LOSS_PLOT
    figure.savefig(loss_path, dpi=80)
    plt.close(figure)

    figure, axes = plt.subplots(1, 2, figsize=(10, 4))
    figure.subplots_adjust(left=0.07, right=0.97, wspace=0.25)
    _draw(axes[0], _series(rows, "val/"), "validation")
    _draw(axes[1], _series(rows, "score"), "best-checkpoint score")
    metric_path = out_dir / METRIC_PLOT
    figure.savefig(metric_path, dpi=80)
    plt.close(figure)
    return loss_path, metric_path
