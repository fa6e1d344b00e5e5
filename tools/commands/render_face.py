"""The face drawn where it can be judged: a strip of faces (eyes, brows, mouth, as the
viewer draws them) a frame every ``every_s``, above the mouth's aperture (JawOpen -
MouthClose), the lips' rounding and the voice's loudness over the same seconds, with the
phones a recogniser aligned (p/b/m marked) under them. ``gesturestream render --face
CURVES.csv --audio WAV -o OUT.png``."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from gesturestream.models.face.model import CURVE_INDEX

Array = NDArray[np.float64]


def _draw_face(axis, curves: Array) -> None:  # type: ignore[no-untyped-def]
    from matplotlib.patches import Ellipse

    def c(name: str) -> float:
        return float(curves[CURVE_INDEX[name]])

    aperture = max(0.0, c("JawOpen") - c("MouthClose"))
    rounded = max(c("MouthFunnel"), c("MouthPucker"))
    spread = (c("MouthStretchLeft") + c("MouthStretchRight") + c("MouthSmileLeft") + c("MouthSmileRight")) / 4
    axis.add_patch(Ellipse((0, 0), 1.7, 2.2, fill=False, color="0.35", lw=1))
    for side, blink in ((1, c("EyeBlinkLeft")), (-1, c("EyeBlinkRight"))):  # the subject's left on the right
        x = 0.38 * side + 0.1 * (c("EyeLookOutLeft") - c("EyeLookInLeft")) * side
        axis.add_patch(Ellipse((x, 0.3), 0.3, 0.02 + 0.18 * (1 - blink), color="#7a2e1d"))
        brow_y = 0.6 + 0.25 * c("BrowInnerUp")
        axis.plot([x - 0.17, x + 0.17], [brow_y, brow_y], color="#7a2e1d", lw=1.5)
    width = 0.55 * (1 + 0.8 * spread - 0.45 * rounded)
    axis.add_patch(Ellipse((0, -0.5 - 0.2 * c("JawOpen")), width, 0.03 + 0.9 * aperture, fill=False, color="#7a2e1d", lw=2))
    axis.set_xlim(-1, 1)
    axis.set_ylim(-1.2, 1.2)
    axis.set_aspect("equal")
    axis.axis("off")


def render_face_sheet(
    curves: Array,
    fps: float,
    out: Path,
    samples: NDArray[np.floating] | None = None,
    rate: int = 16000,
    phones: list[tuple[str, float, float]] | None = None,
    start_s: float = 0.0,
    seconds: float = 3.0,
    every_s: float = 0.1,
    title: str = "",
) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    first = round(start_s * fps)
    last = min(len(curves), first + round(seconds * fps))
    shown = list(range(first, last, max(1, round(every_s * fps))))
    figure = plt.figure(figsize=(max(8.0, 0.8 * len(shown)), 4.4))
    grid = figure.add_gridspec(2, len(shown), height_ratios=[1.1, 1.3], hspace=0.08, wspace=0.02)
    for column, frame in enumerate(shown):
        axis = figure.add_subplot(grid[0, column])
        _draw_face(axis, curves[frame])
        axis.set_title(f"{frame / fps:.1f}", fontsize=7)
    plot = figure.add_subplot(grid[1, :])
    times = np.arange(first, last) / fps
    aperture = np.maximum(0.0, curves[first:last, CURVE_INDEX["JawOpen"]] - curves[first:last, CURVE_INDEX["MouthClose"]])
    rounding = curves[first:last, CURVE_INDEX["MouthFunnel"]] + curves[first:last, CURVE_INDEX["MouthPucker"]]
    plot.plot(times, aperture, color="#7a2e1d", label="aperture (JawOpen - MouthClose)")
    plot.plot(times, rounding, color="#2b6cb0", lw=1, label="rounding (MouthFunnel + MouthPucker)")
    if samples is not None:
        from gesturestream.tools.commands.face_metrics import frame_loudness  # (30 fps, the sessions' rate)

        loud = np.exp(frame_loudness(samples, rate, last)[first:last])
        plot.fill_between(times, 0, 0.6 * loud / max(float(loud.max()), 1e-9), color="0.85", label="loudness (scaled)")
    for name, begin, end in phones or ():
        if end < times[0] or begin > times[-1] or name == "SIL":
            continue
        bilabial = name in ("P", "B", "M")
        if bilabial:
            plot.axvspan(begin, end, color="#f6c343", alpha=0.5, lw=0)
        plot.text((begin + end) / 2, -0.06, name, fontsize=6, ha="center", va="top", color="k" if bilabial else "0.4")
    plot.set_xlim(times[0], times[-1])
    plot.set_ylim(-0.12, 0.8)
    plot.set_xlabel("s (yellow: p/b/m, where the lips should meet)")
    plot.legend(loc="upper right", fontsize=7)
    if title:
        figure.suptitle(title, fontsize=9)
    out.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(out, dpi=90, bbox_inches="tight")
    plt.close(figure)
