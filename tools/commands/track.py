"""``gesturestream track VIDEO`` or ``--camera N``: a person in video drives the served
skeleton (the thesis's section 3.3). MediaPipe's pose landmarker (the ``video`` extra,
``mediapipe==0.10.14``, its model inside the wheel) finds 33 world landmarks per frame on
the CPU; then either

- ``--url ws://HOST:PORT/``: a ``pose`` session on a running server, which retargets,
  filters and sends the frames to its client and every sink (UDP, VMC, the viewer); or
- without ``--url``: retarget and filter here, straight to ``--udp`` (JSONLiveLink),
  ``--vmc`` and/or ``--bvh``.

A file plays at its own frame rate (``--asap``: as fast as it is tracked) with a
progress bar; a camera runs until Ctrl-C or ``--max-frames``. At the end: frames, frames
per second and milliseconds per stage (decode, landmarks, retarget + filter, send).

MediaPipe's own start-up lines (TFLite, glog, protobuf) are hidden unless ``--verbose``:
the landmarker is made and run once on a blank picture with stderr closed, before the
first frame is read, so that warm-up is neither printed nor measured.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import sys
import time
import warnings
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from gesturestream.models.motion.bvh import BvhMotion, write_bvh
from gesturestream.models.motion.clips import ClipLibrary
from gesturestream.models.motion.frame import MotionFrame
from gesturestream.models.motion.humanoid import retarget_for
from gesturestream.models.pose.filters import PoseFilterSettings
from gesturestream.models.pose.retarget import L, PoseSolver, mirror_landmarks
from gesturestream.protocol import client as messages
from gesturestream.server.sinks import Sink, SinkContext, SinkStream, add_sink_arguments, build_sinks, sink_settings_from_args
from gesturestream.tools.client.frames import frame_arrays
from gesturestream.tools.client.wire import ClientConnection, check_url
from gesturestream.tools.errors import CommandError


@dataclass
class StageTimes:
    """Seconds spent per stage, summed over frames."""

    seconds: dict[str, float] = field(default_factory=lambda: {"decode": 0.0, "landmarks": 0.0, "retarget": 0.0, "send": 0.0})
    frames: int = 0
    tracked: int = 0
    # capture (the frame read from the video) -> its frame on the wire: sent to the sinks
    # here, or back from the server with --url
    latencies_s: list[float] = field(default_factory=list)

    def summary(self, wall_s: float) -> dict[str, Any]:
        per_frame = {name: round(1000 * total / max(self.frames, 1), 2) for name, total in self.seconds.items()}
        latency = {}
        if self.latencies_s:
            p50, p99 = np.percentile(self.latencies_s, [50, 99])
            latency = {"latency_ms_p50": round(1000 * float(p50), 1), "latency_ms_p99": round(1000 * float(p99), 1)}
        return {**latency, "frames": self.frames, "with_a_person": self.tracked, "fps": round(self.frames / max(wall_s, 1e-9), 1),
                "ms_per_frame": per_frame}  # fmt: skip


class PoseTracker:
    """MediaPipe's pose landmarker, one frame at a time (video mode: it tracks between frames)."""

    def __init__(self, model_complexity: int = 1, static_images: bool = False, verbose: bool = True) -> None:
        with contextlib.nullcontext() if verbose else _native_stderr_closed():
            if not verbose:
                os.environ.setdefault("GLOG_minloglevel", "2")  # read when MediaPipe's library loads
                os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
                warnings.filterwarnings("ignore", module="google.protobuf")
            try:
                import mediapipe as mp
            except ImportError:
                raise CommandError("track needs the video extra: pip install 'gesturestream[video]'") from None
            self._pose = mp.solutions.pose.Pose(
                static_image_mode=static_images, model_complexity=model_complexity, min_detection_confidence=0.5
            )
            # The first call builds the graph and the TFLite delegate (and logs): done here,
            # on a blank picture, not on the first frame that is timed.
            self._pose.process(np.zeros((64, 64, 3), dtype=np.uint8))

    def landmarks(self, rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """(33, 3) world landmarks in metres and (33,) visibility, or None: nobody seen.
        ``self.image_px`` then holds the (33, 2) landmarks in the picture, in pixels."""
        result = self._pose.process(rgb)
        if result.pose_world_landmarks is None:
            return None
        points = np.array([[p.x, p.y, p.z] for p in result.pose_world_landmarks.landmark])
        visibility = np.array([p.visibility for p in result.pose_world_landmarks.landmark])
        # A landmark outside the picture (legs below a half-body shot) is a guess, whatever
        # its visibility says: such bones hold their rest pose instead.
        image = np.array([[p.x, p.y] for p in result.pose_landmarks.landmark])
        inside = np.all((image >= 0.0) & (image <= 1.0), axis=1)
        self.image_px = image * [rgb.shape[1], rgb.shape[0]]
        return points, np.where(inside, visibility, 0.0)

    def close(self) -> None:
        self._pose.close()


@contextlib.contextmanager
def _native_stderr_closed() -> Iterator[None]:
    """File descriptor 2 to /dev/null for a while: MediaPipe's C++ logs write there
    directly, past Python's sys.stderr."""
    sys.stderr.flush()
    saved = os.dup(2)
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 2)
        yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)


class RootEstimator:
    """How far the body has moved since tracking began (metres, MediaPipe's axes: x to the
    picture's right, y down), from the picture: the anchor's shift in pixels (mid-hips
    when the hips are in the first picture, else mid-shoulders) times metres per pixel
    (the torso's height, or the shoulders' width without hips, in the world landmarks
    over the same in pixels). Depth from one camera is not estimated: z stays 0. A frame
    without its anchor seen holds the last value."""

    def __init__(self, min_visibility: float = 0.5) -> None:
        self.min_visibility = min_visibility
        self._anchor: tuple[str, str] | None = None
        self._origin: np.ndarray | None = None
        self._last = np.zeros(3)

    def __call__(self, points: np.ndarray, visibility: np.ndarray, image_px: np.ndarray) -> np.ndarray:
        def seen(*names: str) -> bool:
            return all(visibility[L[name]] >= self.min_visibility for name in names)

        if self._anchor is None:
            if seen("left_hip", "right_hip", "left_shoulder", "right_shoulder"):
                self._anchor = ("left_hip", "right_hip")
            elif seen("left_shoulder", "right_shoulder"):
                self._anchor = ("left_shoulder", "right_shoulder")
            else:
                return self._last
        a, b = self._anchor
        hips = a == "left_hip"
        if not seen(a, b, *(("left_shoulder", "right_shoulder") if hips else ())):
            return self._last

        def middle(array: np.ndarray, first: str, second: str) -> np.ndarray:
            return (array[L[first]] + array[L[second]]) / 2

        pixel = middle(image_px, a, b)
        if hips:  # the torso's height: the same seen from any side
            metres = np.linalg.norm(middle(points, "left_shoulder", "right_shoulder") - middle(points, a, b))
            pixels = np.linalg.norm(middle(image_px, "left_shoulder", "right_shoulder") - pixel)
        else:
            metres, pixels = np.linalg.norm(points[L[a]] - points[L[b]]), np.linalg.norm(image_px[L[a]] - image_px[L[b]])
        if pixels < 1.0:
            return self._last
        if self._origin is None:
            self._origin = pixel
        moved = (pixel - self._origin) * metres / pixels
        self._last = np.array([moved[0], moved[1], 0.0])
        return self._last


def astronaut_video(path: Path, frames: int = 45, size: tuple[int, int] = (640, 480), fps: float = 30.0) -> Path:
    """A test video: scikit-image's astronaut photograph (NASA, public domain) panned,
    zoomed and turned a little, an MP4 (30 fps unless told) with black borders."""
    import cv2
    from skimage import data

    image = data.astronaut()
    h, w = image.shape[:2]
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, size)  # type: ignore[attr-defined]
    for i in range(frames):
        t = i / max(frames - 1, 1)
        m = cv2.getRotationMatrix2D((w / 2, h / 2), 6 * np.sin(2 * np.pi * t), 0.85 + 0.2 * t)
        m[:, 2] += [(size[0] - w) / 2 + 50 * np.sin(2 * np.pi * t), (size[1] - h) / 2 + 15 * np.cos(2 * np.pi * t)]
        frame = cv2.warpAffine(image, m, size, borderMode=cv2.BORDER_CONSTANT)
        out.write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
    out.release()
    return path


def _open_video(source: str | int) -> Any:
    import cv2

    capture = cv2.VideoCapture(source)
    if not capture.isOpened():
        raise CommandError(f"cannot open {'camera ' if isinstance(source, int) else ''}{source}")
    return capture


class _LocalOutputs:
    """Retarget and filter here; frames to UDP / VMC sinks and a BVH."""

    def __init__(self, args: argparse.Namespace, video_fps: float) -> None:
        self.library = ClipLibrary.load()
        retarget = retarget_for(self.library.skeleton, self.library)
        assert retarget is not None  # the bundled skeleton has a map
        self.solver = PoseSolver(retarget, 1.0 / video_fps, PoseFilterSettings(args.min_cutoff, args.beta))
        self.sinks: list[Sink] = []
        self.streams: list[SinkStream] = []
        self.translations: list[np.ndarray] = []
        self.rotations: list[np.ndarray] = []

    async def open(self, args: argparse.Namespace, times: StageTimes) -> None:
        self.sinks = await build_sinks(sink_settings_from_args(args), SinkContext(library=self.library))
        self.streams = [sink.open(args.subject, self.library.skeleton, (), None) for sink in self.sinks]

    async def frame(self, seq: int, time_s: float, began: float, landmarks: _Landmarks, times: StageTimes) -> None:
        located = time.perf_counter()
        points, visibility, root_m = landmarks
        translations, rotations = self.solver.solve(points, visibility, time_s, root_m)
        motion = MotionFrame(seq, time_s, translations, rotations)
        for stream in self.streams:
            stream.publish(motion)
        self.translations.append(translations)
        self.rotations.append(rotations)
        done = time.perf_counter()
        times.seconds["retarget"] += done - located
        times.latencies_s.append(done - began)

    async def close(self, summary: dict[str, Any], bvh: Path | None, video_fps: float) -> None:
        for sink in self.sinks:
            sink.close()
        summary["frames_out"] = len(self.rotations)
        if bvh and self.rotations:
            motion = BvhMotion.from_transforms(
                self.library.skeleton, 1 / video_fps, np.array(self.translations), np.array(self.rotations)
            )
            write_bvh(bvh, motion)


_Landmarks = tuple[np.ndarray, np.ndarray, np.ndarray]  # points (m), visibility, the root's offset (m)


class _ServerOutputs:
    """Landmarks to a server's pose session; its frames read back (and timed) as they come."""

    def __init__(self, url: str) -> None:
        self.url = url
        self.connection: ClientConnection | None = None
        self.received: list[dict[str, Any]] = []
        self.captured: dict[float, float] = {}  # time_s -> when its video frame was read (perf_counter)
        self.reader: asyncio.Task[None] | None = None

    async def open(self, args: argparse.Namespace, times: StageTimes) -> None:
        self.connection = connection = await ClientConnection.open(self.url)
        await connection.send(messages.start(source="pose", subject=args.subject, filter_min_cutoff_hz=args.min_cutoff,
                                             filter_beta=args.beta))  # fmt: skip
        ready = await connection.receive()
        if ready is None or ready.get("type") != "ready":
            raise CommandError(f"the server refused the pose session: {ready}")
        self.received.append(ready)
        self.reader = asyncio.ensure_future(_collect(connection, self.received, self.captured, times))

    async def frame(self, seq: int, time_s: float, began: float, landmarks: _Landmarks, times: StageTimes) -> None:
        assert self.connection is not None
        points, visibility, root_m = landmarks
        sent = time.perf_counter()
        self.captured[round(time_s, 6)] = began
        await self.connection.send(
            messages.landmarks(
                np.round(points, 5).tolist(), time_s, np.round(visibility, 4).tolist(), np.round(root_m, 5).tolist()
            )
        )
        times.seconds["send"] += time.perf_counter() - sent

    async def close(self, summary: dict[str, Any], bvh: Path | None, video_fps: float) -> None:
        if self.connection is not None and self.reader is not None:
            await self.connection.send(messages.end())
            await asyncio.wait_for(self.reader, 30)
            await self.connection.close()
        summary["frames_out"] = sum(1 for m in self.received if m.get("type") == "frame")
        if bvh:
            _received_bvh(bvh, self.received, video_fps)


async def _track(args: argparse.Namespace) -> dict[str, Any]:
    import cv2

    source: str | int = args.camera if args.camera is not None else str(args.video)
    capture = _open_video(source)
    video_fps = float(capture.get(cv2.CAP_PROP_FPS) or 0.0) or 30.0
    total = int(capture.get(cv2.CAP_PROP_FRAME_COUNT) or 0) if args.camera is None else 0
    times = StageTimes()
    outputs = _ServerOutputs(args.url) if args.url else _LocalOutputs(args, video_fps)
    await outputs.open(args, times)
    tracker = PoseTracker(args.model_complexity, verbose=args.verbose)  # after the server said yes: its warm-up takes seconds
    origin = time.monotonic()
    try:
        await _track_frames(args, capture, tracker, outputs, times, video_fps, total, origin)
    except KeyboardInterrupt:
        pass
    finally:
        capture.release()
        tracker.close()
    summary = times.summary(time.monotonic() - origin)
    await outputs.close(summary, args.bvh, video_fps)
    return summary


async def _track_frames(
    args: argparse.Namespace,
    capture: Any,
    tracker: PoseTracker,
    outputs: _LocalOutputs | _ServerOutputs,
    times: StageTimes,
    video_fps: float,
    total: int,
    origin: float,
) -> None:
    """Every video frame's landmarks to the outputs, a file at its own rate."""
    import cv2
    from tqdm import tqdm

    root_estimator = RootEstimator()
    to_server = isinstance(outputs, _ServerOutputs)
    progress = tqdm(total=total or None, unit="frame", disable=args.camera is not None or not sys.stderr.isatty())
    index = 0
    try:
        while args.max_frames is None or index < args.max_frames:
            began = time.perf_counter()
            ok, bgr = capture.read()
            if not ok:
                break
            rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
            decoded = time.perf_counter()
            # In a thread, so that frames coming back from a server are read (and timed) while
            # the landmarker works, not after it: it holds the core for tens of milliseconds.
            found = await asyncio.to_thread(tracker.landmarks, rgb) if to_server else tracker.landmarks(rgb)
            time_s = index / video_fps if args.camera is None else time.monotonic() - origin
            times.frames += 1
            times.seconds["decode"] += decoded - began
            times.seconds["landmarks"] += time.perf_counter() - decoded
            if found is not None:
                points, visibility = mirror_landmarks(*found) if args.mirror else found
                root_m = root_estimator(found[0], found[1], tracker.image_px).copy()
                if args.mirror:  # in a mirror, a step to the person's left shows to the picture's left
                    root_m[0] = -root_m[0]
                times.tracked += 1
                await outputs.frame(times.tracked - 1, time_s, began, (points, visibility, root_m), times)
            index += 1
            progress.update(1)
            # A file plays at its own rate; behind it (tracking slower than the video) or with
            # --asap, the loop still yields once a frame so the frames coming back are read.
            delay = origin + index / video_fps - time.monotonic() if args.camera is None and not args.asap else 0.0
            await asyncio.sleep(max(delay, 0.0))
    finally:
        progress.close()


async def _collect(
    connection: ClientConnection, received: list[dict[str, Any]], captured: dict[float, float], times: StageTimes
) -> None:
    while (message := await connection.receive()) is not None:
        received.append(message)
        if message.get("type") == "frame" and (began := captured.pop(message["time_s"], None)) is not None:
            times.latencies_s.append(time.perf_counter() - began)
        if message.get("type") == "end":
            return


def _received_bvh(path: Path, received: list[dict[str, Any]], fps: float) -> None:
    from gesturestream.tools.client.frames import skeleton_from_ready

    ready = next((m for m in received if m.get("type") == "ready"), None)
    frames = [m for m in received if m.get("type") == "frame"]
    if ready is None or not frames:
        return
    skeleton = skeleton_from_ready(ready)
    arrays = [frame_arrays(frame, ready) for frame in frames]
    write_bvh(
        path, BvhMotion.from_transforms(skeleton, 1 / fps, np.array([a for a, _ in arrays]), np.array([b for _, b in arrays]))
    )


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("video", type=Path, nargs="?", help="a video file (or --camera N)")
    parser.add_argument("--camera", type=int, default=None, help="a camera by index (OpenCV)")
    parser.add_argument("--url", help="stream as a pose session to this server (ws://... or tcp://...)")
    add_sink_arguments(parser, "tool")  # --udp, --vmc, ... (server/sinks/): without --url
    parser.add_argument("--bvh", type=Path, help="record the motion as BVH")
    parser.add_argument("--subject", default="gesturestream-video")
    parser.add_argument("--mirror", action="store_true", help="the video is mirrored (a selfie view)")
    parser.add_argument("--min-cutoff", type=float, default=PoseFilterSettings.min_cutoff_hz, help="1-euro cutoff at rest, Hz")
    parser.add_argument("--beta", type=float, default=PoseFilterSettings.beta, help="1-euro speed coefficient")
    parser.add_argument(
        "--model-complexity", type=int, choices=[0, 1, 2], default=1, help="MediaPipe's pose model (0 lite, 1 full)"
    )
    parser.add_argument("--asap", action="store_true", help="a file as fast as it is tracked, not at its frame rate")
    parser.add_argument("--max-frames", type=int, default=None)
    parser.add_argument("--verbose", action="store_true", help="show MediaPipe's own log lines too")


def run(args: argparse.Namespace) -> int:
    if (args.video is None) == (args.camera is None):
        raise CommandError("give a video file or --camera N")
    sinks = sink_settings_from_args(args)
    if args.url and sinks:
        raise CommandError("--udp and --vmc are for tracking without a server; a server has its own --udp-target")
    if not (args.url or sinks or args.bvh):
        raise CommandError("no output: give --url (a server), --udp, --vmc and/or --bvh")
    if args.video is not None and not args.video.is_file():
        raise CommandError(f"no such video file: {args.video}")
    if args.url:
        check_url(args.url)
    if not args.verbose:  # OpenCV's own lines (a camera it cannot open) before ours; read when cv2 loads
        os.environ.setdefault("OPENCV_LOG_LEVEL", "OFF")
    summary = asyncio.run(_track(args))
    print(json.dumps(summary, indent=2))
    return 0 if summary["frames"] else 1


def bench_track(seconds: float) -> dict[str, Any]:
    """``gesturestream bench --scenario track``: the astronaut video at 640 x 480, tracked
    as fast as it goes on one core (this process and its threads pinned to it), retargeted,
    filtered and sent as JSONLiveLink datagrams to a local port."""
    import os
    import socket
    import tempfile

    core = min(os.sched_getaffinity(0))
    os.sched_setaffinity(0, {core})
    with tempfile.TemporaryDirectory() as scratch, socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as receiver:
        receiver.bind(("127.0.0.1", 0))
        video = astronaut_video(Path(scratch) / "astronaut.mp4", frames=max(30, int(seconds * 30)))
        parser = argparse.ArgumentParser()
        add_arguments(parser)
        args = parser.parse_args([str(video), "--asap", "--udp", f"127.0.0.1:{receiver.getsockname()[1]}"])
        summary = asyncio.run(_track(args))
    return {"video": "astronaut 640x480 30 fps", "core": core, **summary}
