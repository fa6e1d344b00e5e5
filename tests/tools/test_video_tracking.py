"""The video path with the real pose model: MediaPipe 0.10.14 (the ``video`` extra) on a
real photograph, scikit-image's ``astronaut`` (NASA, public domain), on a short video made
from it, and ``gesturestream track`` feeding a server over a real socket. Skipped, with
the reason, where the extra is not installed."""

import asyncio
import json

import numpy as np
import pytest

cv2 = pytest.importorskip("cv2", reason="the video extra (mediapipe, opencv) is not installed")
pytest.importorskip("mediapipe", reason="the video extra (mediapipe==0.10.14) is not installed")
skimage_data = pytest.importorskip("skimage.data", reason="the video extra (scikit-image) is not installed")

from gesturestream.models.motion.bvh import read_bvh  # noqa: E402
from gesturestream.models.motion.clips import ClipLibrary  # noqa: E402
from gesturestream.models.motion.humanoid import retarget_for  # noqa: E402
from gesturestream.models.motion.skeleton import forward_kinematics  # noqa: E402
from gesturestream.models.pose.retarget import L, LandmarkRetarget  # noqa: E402
from gesturestream.server.app import GestureServer  # noqa: E402
from gesturestream.server.config import ServerConfig  # noqa: E402
from gesturestream.tools.cli import main  # noqa: E402
from gesturestream.tools.commands.track import PoseTracker, RootEstimator, astronaut_video, mirror_landmarks  # noqa: E402
from tests.conftest import scaled  # noqa: E402


@pytest.fixture(scope="module")
def astronaut():
    return skimage_data.astronaut()  # 512 x 512 RGB


@pytest.fixture(scope="module")
def retarget():
    library = ClipLibrary.load()
    return retarget_for(library.skeleton, library)


def _sides(retarget, points, visibility):
    """Each elbow's and wrist's coordinate along the character's left (cm from the chest)."""
    tracker = LandmarkRetarget(retarget)
    translations, rotations = tracker.pose(points, visibility, 1 / 30)
    positions, _ = forward_kinematics(retarget.skeleton.parents, translations[None], rotations[None])
    names = retarget.skeleton.names
    chest = positions[0, names.index("Chest")]
    left_axis = retarget.basis[:, 0]
    return {joint: float((positions[0, names.index(joint)] - chest) @ left_axis) for joint in
            ("LowerArm_L", "Hand_L", "LowerArm_R", "Hand_R")}  # fmt: skip


@pytest.mark.unit
def test_the_photograph_gives_a_body_with_its_arms_on_their_own_sides(astronaut, retarget):
    tracker = PoseTracker(static_images=True)
    try:
        found = tracker.landmarks(astronaut)
        assert found is not None
        points, visibility = found
        # The camera sees her left shoulder on the image's right: +x in MediaPipe's world axes.
        assert points[L["left_shoulder"], 0] > points[L["right_shoulder"], 0]
        assert visibility[L["left_shoulder"]] > 0.9 and visibility[L["right_shoulder"]] > 0.9
        sides = _sides(retarget, points, visibility)
        assert sides["LowerArm_L"] > 10 and sides["LowerArm_R"] < -10  # left arm on the left, right on the right
        # The mirrored photo, tracked with --mirror, is the same body.
        mirrored = tracker.landmarks(np.ascontiguousarray(astronaut[:, ::-1]))
        assert mirrored is not None
        again = _sides(retarget, *mirror_landmarks(*mirrored))
        assert again["LowerArm_L"] > 10 and again["LowerArm_R"] < -10
    finally:
        tracker.close()


def _write_video(path, image, frames=45):
    return astronaut_video(path, frames)


@pytest.mark.unit
@pytest.mark.slow
def test_a_video_of_the_photograph_tracks_without_losing_the_person(astronaut, tmp_path, capsys):
    video, bvh = tmp_path / "astronaut.mp4", tmp_path / "tracked.bvh"
    _write_video(video, astronaut)
    assert main(["track", str(video), "--asap", "--bvh", str(bvh)]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["frames"] == 45 and summary["with_a_person"] == 45 and summary["frames_out"] == 45
    assert set(summary["ms_per_frame"]) == {"decode", "landmarks", "retarget", "send"}
    motion = read_bvh(bvh)
    library = ClipLibrary.load()
    assert motion.skeleton.names == library.skeleton.names and motion.frame_count == 45 and motion.fps == pytest.approx(30)


@pytest.mark.sockets
async def test_track_feeds_a_pose_session_on_a_server(astronaut, tmp_path, capsys):
    video = tmp_path / "astronaut.mp4"
    _write_video(video, astronaut, frames=30)
    server = GestureServer(ServerConfig(ws_port=0, tcp_port=None, speech=False))
    await server.start()
    try:
        url = f"ws://127.0.0.1:{server.ws_port}/"
        bvh = tmp_path / "received.bvh"
        code = await asyncio.wait_for(asyncio.to_thread(main, ["track", str(video), "--url", url, "--bvh", str(bvh)]), scaled(60))
    finally:
        await server.stop()
    assert code == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["with_a_person"] == 30 and summary["frames_out"] == 30  # one frame back per tracked frame
    assert 0 < summary["latency_ms_p50"] <= summary["latency_ms_p99"]  # video frame read -> its frame back
    assert read_bvh(bvh).frame_count == 30


@pytest.mark.sockets
async def test_track_times_frames_back_from_a_server_as_they_come_when_tracking_is_slower_than_the_video(tmp_path, capsys):
    """A 240 fps video: the landmarker (tens of ms a frame) is always behind it. The frames
    coming back were read only when the loop next waited -- at the end of the run -- and
    the latency said p50 2.4 s for a 3 s run (measured); now they are read while the
    landmarker works: within a few frames' work of their capture."""
    video = astronaut_video(tmp_path / "fast.mp4", frames=40, fps=240.0)
    server = GestureServer(ServerConfig(ws_port=0, tcp_port=None, speech=False))
    await server.start()
    try:
        url = f"ws://127.0.0.1:{server.ws_port}/"
        code = await asyncio.wait_for(asyncio.to_thread(main, ["track", str(video), "--url", url]), scaled(60))
    finally:
        await server.stop()
    assert code == 0
    summary = json.loads(capsys.readouterr().out)
    work_ms = summary["ms_per_frame"]["decode"] + summary["ms_per_frame"]["landmarks"] + summary["ms_per_frame"]["send"]
    assert summary["frames_out"] == 40
    assert summary["latency_ms_p50"] < 3 * work_ms + 100, summary


@pytest.mark.unit
@pytest.mark.slow
def test_the_root_follows_the_picture_sideways(astronaut, tmp_path):
    """The pan video moves the photo 50 px left and right: the estimated root follows it
    (x), in metres of the person's size."""
    video = astronaut_video(tmp_path / "pan.mp4", frames=45)
    capture = cv2.VideoCapture(str(video))
    tracker, estimate = PoseTracker(), RootEstimator()
    xs = []
    try:
        while True:
            ok, bgr = capture.read()
            if not ok:
                break
            found = tracker.landmarks(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
            assert found is not None
            xs.append(estimate(found[0], found[1], tracker.image_px)[0])
    finally:
        capture.release()
        tracker.close()
    pan = 50 * np.sin(2 * np.pi * np.arange(len(xs)) / (len(xs) - 1))  # px, as astronaut_video moves it
    assert np.corrcoef(xs, pan)[0, 1] > 0.9
    assert 0.05 < np.ptp(xs) < 1.0  # ~100 px of a ~500 px tall photo of a person: tens of cm
