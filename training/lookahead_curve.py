"""Motion quality against encoder look-ahead, from ``gesturestream evaluate`` reports:
``python -m gesturestream.training.lookahead_curve REPORT.json ... -o curve.png`` (each report's model
metadata names its look-ahead). Prints the table it plots."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

METRICS = ("l1_position_cm", "l1_rotation_rad", "semantic_distance", "beat_alignment", "acceleration_cm_s2", "fgd")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("reports", type=Path, nargs="+")
    parser.add_argument("-o", "--out", type=Path, required=True)
    args = parser.parse_args(argv)
    rows = []
    for path in args.reports:
        report = json.loads(path.read_text())
        rows.append((float(report["lookahead_ms"]), report["methods"]["model"], report["methods"]["ground_truth"]))
    rows.sort(key=lambda r: r[0])
    print("| look-ahead (ms) | " + " | ".join(METRICS) + " |")
    print("|---" * (len(METRICS) + 1) + "|")
    for lookahead, model, _ in rows:
        print(f"| {lookahead:.0f} | " + " | ".join(f"{model[m]:.4g}" for m in METRICS) + " |")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(1, len(METRICS), figsize=(3.0 * len(METRICS), 2.8))
    for axis, metric in zip(axes, METRICS, strict=True):
        axis.plot([r[0] for r in rows], [r[1][metric] for r in rows], "o-", color="#c0392b", label="model")
        axis.axhline(rows[0][2][metric], color="#7f8c8d", linestyle="--", label="capture")
        axis.set_xlabel("look-ahead (ms)", fontsize=8)
        axis.set_title(metric, fontsize=9)
    axes[0].legend(fontsize=7)
    figure.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(args.out, dpi=80)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
