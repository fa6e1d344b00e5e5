"""Draw a BVH as a strip of stick-figure frames (PNG) or a video (MP4, optionally with
its audio), to look at motion before claiming anything about it.
``gesturestream render FILE -o strip.png --video clip.mp4 --audio speech.wav``."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np

from gesturestream.models.motion.bvh import BvhMotion
from gesturestream.models.motion.rotations import FloatArray, quat_rotate
from gesturestream.models.motion.skeleton import forward_kinematics
from gesturestream.tools.client.frames import read_bvh_for_command
from gesturestream.tools.client.speech_files import read_speech_file
from gesturestream.tools.errors import CommandError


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
    _draw_strip(bone_segments(motion), motion.fps, out, panels, title, up_axis)


def render_humanoid_strip(
    positions: FloatArray, parent_index: object, out: Path, fps: float = 10.0, panels: int = 8, title: str = ""
) -> None:
    """A humanoid as a VMC receiver shows it: ``positions`` (F, B, 3) of its bones in
    Unity axes (metres, Y up, facing +Z) with each bone's parent index (-1: none). Seen
    from the front, as a camera facing it would: the character's right (+X) on the left."""
    parents = [int(p) for p in np.asarray(parent_index)]
    segments = np.stack([np.stack([positions[:, p], positions[:, j]], axis=1) for j, p in enumerate(parents) if p >= 0], axis=1)
    screen = segments * np.array([-100.0, 100.0, 100.0])  # cm; x mirrored for the front view
    _draw_strip(screen, fps, out, panels, title, up_axis=1)


def _draw_strip(segments: FloatArray, fps: float, out: Path, panels: int, title: str, up_axis: int) -> None:
    """``segments`` (F, bones, 2, 3): front view across axis 0 (or the first non-up
    axis), side view across the other."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    frames = np.linspace(0, len(segments) - 1, panels).round().astype(int)
    horizontal = [a for a in range(3) if a != up_axis]  # front view across, side view across
    up = segments[..., up_axis]
    low, high = up.min(), up.max()
    half_width = 0.32 * (high - low)
    figure, axes = plt.subplots(2, panels, figsize=(1.5 * panels, 6.0), squeeze=False)
    for row, (across_axis, label) in enumerate(zip(horizontal, ("front", "side"), strict=True)):
        across = segments[..., across_axis]
        for axis, frame in zip(axes[row], frames, strict=True):
            _draw_figure(axis, across[frame], up[frame], half_width, (low, high), linewidth=2.0)
            axis.set_title(f"{label} {frame / fps:.2f} s", fontsize=8)
    if title:
        figure.suptitle(title, fontsize=10)
    figure.tight_layout()
    figure.savefig(out, dpi=80)
    plt.close(figure)


def _draw_figure(
    axis: Any, across: FloatArray, up: FloatArray, half_width: float, height_range: tuple[float, float], linewidth: float
) -> None:
    """One stick figure in one panel: the bones' (bones, 2) coordinates across and up,
    centred across, the motion's whole height range shown, no axes."""
    centre = across.mean()
    for (x0, x1), (y0, y1) in zip(across, up, strict=True):
        axis.plot([x0, x1], [y0, y1], color="#1f3b73", linewidth=linewidth, solid_capstyle="round")
    axis.set_xlim(centre - half_width, centre + half_width)
    axis.set_ylim(height_range[0] - 5, height_range[1] + 5)
    axis.set_aspect("equal")
    axis.axis("off")


def render_contact_sheet(
    motions: list[tuple[str, BvhMotion]], out: Path, seconds: float = 10.0, every_s: float = 0.5, start_s: float = 0.0
) -> None:
    """A frame every ``every_s`` for ``seconds`` from ``start_s``, two rows per motion
    (front, side), each motion labelled and scaled to its own height: the model beside
    real capture, to look at before any figure."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    times = start_s + np.arange(round(seconds / every_s)) * every_s
    figure, axes = plt.subplots(2 * len(motions), len(times), figsize=(0.9 * len(times), 2.6 * len(motions)), squeeze=False)
    for index, (label, motion) in enumerate(motions):
        segments = bone_segments(motion)
        up = segments[..., 1]
        low, high = up.min(), up.max()
        half_width = 0.32 * (high - low)
        frames = np.minimum((times * motion.fps).round().astype(int), motion.frame_count - 1)
        for view, across_axis in enumerate((0, 2)):
            row = axes[2 * index + view]
            across = segments[..., across_axis]
            for axis, frame, time_s in zip(row, frames, times, strict=True):
                _draw_figure(axis, across[frame], up[frame], half_width, (low, high), linewidth=1.2)
                if view == 0:
                    axis.set_title(f"{time_s:.1f} s", fontsize=7)
            row[0].text(
                -0.1, 0.5, f"{label}\n{('front', 'side')[view]}", transform=row[0].transAxes, ha="right", va="center", fontsize=8
            )
    figure.tight_layout()
    figure.savefig(out, dpi=90)
    plt.close(figure)


def render_video(
    motion: BvhMotion, out: Path, audio: Path | None = None, up_axis: int = 1, title: str = "", fps: float | None = None
) -> None:
    """Front and side views, one video frame per motion frame, with the audio muxed in
    when given (H.264 + AAC; ffmpeg from the imageio-ffmpeg package)."""
    import subprocess

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    segments = bone_segments(motion)
    horizontal = [a for a in range(3) if a != up_axis]
    up = segments[..., up_axis]
    low, high = up.min(), up.max()
    half_width = 0.32 * (high - low)
    figure, axes = plt.subplots(1, 2, figsize=(6.4, 6.4), dpi=100)
    lines = []
    for axis, across_axis, label in zip(axes, horizontal, ("front", "side"), strict=True):
        centre = segments[..., across_axis].mean()
        axis.set_xlim(centre - half_width, centre + half_width)
        axis.set_ylim(low - 5, high + 5)
        axis.set_aspect("equal")
        axis.axis("off")
        axis.set_title(label, fontsize=9)
        lines.append([axis.plot([], [], color="#1f3b73", linewidth=2.0)[0] for _ in range(segments.shape[1])])
    caption = figure.suptitle(title, fontsize=9)
    figure.canvas.draw()
    width, height = figure.canvas.get_width_height()
    command = _ffmpeg_command(width, height, fps or motion.fps, audio, out)
    encoder = subprocess.Popen(command, stdin=subprocess.PIPE)
    assert encoder.stdin is not None
    try:
        for frame in range(motion.frame_count):
            for view, across_axis in enumerate(horizontal):
                for bone, line in enumerate(lines[view]):
                    line.set_data(segments[frame, bone, :, across_axis], up[frame, bone])
            caption.set_text(f"{title}  {frame / motion.fps:6.2f} s".strip())
            figure.canvas.draw()
            encoder.stdin.write(bytes(figure.canvas.buffer_rgba()))  # type: ignore[attr-defined]  # Agg canvas
    finally:
        encoder.stdin.close()
        encoder.wait()
        plt.close(figure)
    if encoder.returncode != 0:
        raise RuntimeError(f"ffmpeg failed with exit code {encoder.returncode}")


def _ffmpeg_command(width: int, height: int, rate: float, audio: Path | None, out: Path) -> list[str]:
    """ffmpeg reading RGBA frames on its stdin at ``rate``, H.264 out, the audio muxed in
    as AAC when given (ffmpeg from the imageio-ffmpeg package)."""
    import imageio_ffmpeg

    command = [imageio_ffmpeg.get_ffmpeg_exe(), "-y", "-loglevel", "error", "-f", "rawvideo", "-pix_fmt", "rgba"]
    command += ["-s", f"{width}x{height}", "-r", str(rate), "-i", "-"]
    if audio is not None:
        command += ["-i", str(audio), "-c:a", "aac", "-shortest"]
    return [*command, "-c:v", "libx264", "-pix_fmt", "yuv420p", str(out)]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "file", type=Path, help="BVH file; or a face's Live Link Face CSV (generate/client --curves): -o draws its faces"
    )
    parser.add_argument("-o", "--output", type=Path, help="image strip (PNG) to write")
    parser.add_argument("--video", type=Path, help="video (MP4) to write")
    parser.add_argument("--audio", type=Path, help="wav to put under the video (a face CSV: its loudness and phones)")
    parser.add_argument("--panels", type=int, default=8)
    parser.add_argument("--title", default="")
    parser.add_argument(
        "--up-axis", choices=["x", "y", "z"], default="y", help="the file's up axis (y for BVH, z for --coordinates unreal)"
    )
    parser.add_argument("--sheet", type=Path, help="contact sheet (PNG): a frame every --every-s, front and side")
    parser.add_argument(
        "--beside", type=Path, action="append", default=[], metavar="BVH", help="--sheet: also this file (repeatable)"
    )
    parser.add_argument(
        "--beside-fps", type=float, default=None, help="--beside: the files' true frame rate, if a header is wrong"
    )
    parser.add_argument("--every-s", type=float, default=0.5, help="--sheet: seconds between frames")
    parser.add_argument("--seconds", type=float, default=10.0, help="--sheet: how long a stretch")
    parser.add_argument("--start-s", type=float, default=0.0, help="--sheet: where it starts")


def run_face(args: argparse.Namespace) -> int:
    from gesturestream.tools.client.face_csv import read_face_csv
    from gesturestream.tools.commands.render_face import render_face_sheet

    if args.output is None:
        raise CommandError("a face CSV draws a sheet: give -o FACES.png")
    try:
        _, rows = read_face_csv(args.file)
    except (ValueError, KeyError, OSError) as error:
        raise CommandError(f"{args.file}: {error}") from None
    samples, phones = None, None
    if args.audio is not None:
        from gesturestream.models.dataset.genea import read_audio
        from gesturestream.tools.commands.face_metrics import align_phones, transcript_words

        read_speech_file(args.audio, quiet=True)  # a bad file is one line, not a traceback
        samples = read_audio(args.audio, 16000)
        phones = align_phones(samples, transcript_words(args.audio, samples)[0])
    every_s = args.every_s if args.every_s != 0.5 else 0.1  # the sheet's default is the body's
    seconds = args.seconds if args.seconds != 10.0 else 3.0
    # The CSV's rows are the session's frames (30 fps, the bundled model's rate).
    render_face_sheet(np.asarray(rows), 30.0, args.output, samples, 16000, phones, args.start_s, seconds, every_s, args.title)
    print(f"render: wrote {args.output}")
    return 0


def run(args: argparse.Namespace) -> int:
    if args.file.suffix.lower() == ".csv":
        return run_face(args)
    if args.output is None and args.video is None and args.sheet is None:
        raise CommandError("give -o STRIP.png, --video CLIP.mp4 and/or --sheet SHEET.png")
    if args.beside and args.sheet is None:
        raise CommandError("--beside goes on a --sheet")
    if args.audio is not None and args.video is None:
        raise CommandError("--audio goes under a --video")
    motion = read_bvh_for_command(args.file)
    if args.audio is not None:
        read_speech_file(args.audio, quiet=True)  # ffmpeg muxes any format; a bad file is told before the slow drawing
    up = "xyz".index(args.up_axis)
    if args.output is not None:
        render_strip(motion, args.output, args.panels, args.title, up_axis=up)
        print(f"render: wrote {args.output}")
    if args.video is not None:
        render_video(motion, args.video, args.audio, up_axis=up, title=args.title)
        print(f"render: wrote {args.video}")
    if args.sheet is not None:
        motions = [(args.title or args.file.stem, motion)]
        for path in args.beside:
            beside = read_bvh_for_command(path, short_ok=True)
            if args.beside_fps:
                beside = BvhMotion(beside.skeleton, 1.0 / args.beside_fps, beside.channel_values)
            motions.append((path.stem, beside))
        render_contact_sheet(motions, args.sheet, args.seconds, args.every_s, args.start_s)
        print(f"render: wrote {args.sheet}")
    return 0
