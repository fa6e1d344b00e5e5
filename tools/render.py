"""Draw a BVH as a strip of stick-figure frames (PNG), to look at motion before
claiming anything about it. ``gesturestream render FILE -o strip.png``."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from models.bvh import BvhMotion, read_bvh
from models.rotations import FloatArray, quat_rotate
from models.skeleton import forward_kinematics


def bone_segments(motion: BvhMotion) -> FloatArray:
    """``(F, bones, 2, 3)`` global start/end points of every bone, End Sites included."""
    skeleton = motion.skeleton
    positions, rotations = forward_kinematics(skeleton.parents, motion.local_translations(), motion.local_rotations())
    segments = [np.stack([positions[:, p], positions[:, j]], axis=1) for j, p in enumerate(skeleton.parents) if p >= 0]
    for parent, offset in skeleton.end_sites:
        tip = positions[:, parent] + quat_rotate(rotations[:, parent], np.asarray(offset))
        segments.append(np.stack([positions[:, parent], tip], axis=1))
    return np.stack(segments, axis=1)


def render_strip(motion: BvhMotion, out: Path, panels: int = 8, title: str = "", up_axis: int = 1) -> None:
    """Front view (top row) and side view (bottom row) of ``panels`` evenly spaced frames."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    segments = bone_segments(motion)
    frames = np.linspace(0, motion.frame_count - 1, panels).round().astype(int)
    horizontal = [a for a in range(3) if a != up_axis]  # front view across, side view across
    up = segments[..., up_axis]
    low, high = up.min(), up.max()
    half_width = 0.32 * (high - low)
    figure, axes = plt.subplots(2, panels, figsize=(1.5 * panels, 6.0), squeeze=False)
    for row, (across_axis, label) in enumerate(zip(horizontal, ("front", "side"), strict=True)):
        across = segments[..., across_axis]
        for axis, frame in zip(axes[row], frames, strict=True):
            centre = across[frame].mean()
            for (x0, x1), (y0, y1) in zip(across[frame], up[frame], strict=True):
                axis.plot([x0, x1], [y0, y1], color="#1f3b73", linewidth=2.0, solid_capstyle="round")
            axis.set_xlim(centre - half_width, centre + half_width)
            axis.set_ylim(low - 5, high + 5)
            axis.set_aspect("equal")
            axis.set_title(f"{label} {frame / motion.fps:.2f} s", fontsize=8)
            axis.axis("off")
    if title:
        figure.suptitle(title, fontsize=10)
    figure.tight_layout()
    figure.savefig(out, dpi=80)
    plt.close(figure)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", type=Path, help="BVH file")
    parser.add_argument("-o", "--output", type=Path, required=True, help="PNG to write")
    parser.add_argument("--panels", type=int, default=8)
    parser.add_argument("--title", default="")
    parser.add_argument(
        "--up-axis", choices=["x", "y", "z"], default="y", help="the file's up axis (y for BVH, z for --coordinates unreal)"
    )


def run(args: argparse.Namespace) -> int:
    render_strip(read_bvh(args.file), args.output, args.panels, args.title, up_axis="xyz".index(args.up_axis))
    print(f"render: wrote {args.output}")
    return 0
