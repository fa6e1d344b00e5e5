"""What ``gesturestream evaluate`` shows of its report: the metrics table (printed, as
Markdown) and a bar plot per metric (``OUT/metrics.png``)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any


def print_table(report: dict[str, Any]) -> str:
    table = report["methods"]
    columns = sorted(
        {k for row in table.values() for k in row}, key=lambda k: list(table["model"]).index(k) if k in table["model"] else 99
    )
    lines = ["| method | " + " | ".join(columns) + " |", "|---" * (len(columns) + 1) + "|"]
    for name, row in table.items():
        lines.append(f"| {name} | " + " | ".join(f"{row[c]:.4g}" if c in row else "" for c in columns) + " |")
    text = "\n".join(lines)
    print(text)
    print(json.dumps(report["checks"], indent=2))
    return text


def plot(report: dict[str, Any], out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    table = report["methods"]
    columns = list(table["model"])
    figure, axes = plt.subplots(2, (len(columns) + 1) // 2, figsize=(3.0 * ((len(columns) + 1) // 2), 6.0), squeeze=False)
    for axis, column in zip(axes.ravel(), columns, strict=False):
        names = [n for n in table if column in table[n]]
        axis.bar(
            range(len(names)), [table[n][column] for n in names], color=["#c0392b" if n == "model" else "#7f8c8d" for n in names]
        )
        axis.set_xticks(range(len(names)), names, rotation=45, ha="right", fontsize=7)
        axis.set_title(column, fontsize=9)
    for axis in axes.ravel()[len(columns) :]:
        axis.axis("off")
    figure.tight_layout()
    figure.savefig(out / "metrics.png", dpi=80)
    plt.close(figure)
