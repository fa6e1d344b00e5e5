"""The live viewer page in a real browser: headless Chromium (Debian's ``chromium`` and
``chromium-driver``) driven by Selenium loads the page from a server on port 0, streams a
clip session and a speech session from a WAV file played as the microphone, and draws
them. Skipped, with the reason, where Chromium or its driver is not installed, except
where GESTURESTREAM_REQUIRE_BROWSER=1 (.ci/run sets it): there a missing browser fails."""

import asyncio
import json
import os
import shutil
import threading
import time
import wave
from pathlib import Path

import numpy as np
import pytest

from gesturestream.server.app import GestureServer
from gesturestream.server.config import ServerConfig
from gesturestream.server.viewer import FILES, PAGE_DIR
from gesturestream.tools.client.run import write_wav_pcm16
from tests.conftest import FIXTURES, http_get, scaled

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
DRIVER = shutil.which("chromedriver") or (
    "/usr/lib/chromium/chromedriver" if Path("/usr/lib/chromium/chromedriver").exists() else None
)
browser_test = pytest.mark.slow  # a headless browser: 10-40 s a test


def _require_browser() -> None:
    if CHROMIUM is not None and DRIVER is not None:
        return
    reason = "headless Chromium and chromium-driver are not installed (apt-get install chromium chromium-driver)"
    if os.environ.get("GESTURESTREAM_REQUIRE_BROWSER") == "1":
        pytest.fail(reason)
    pytest.skip(reason)


@pytest.mark.sockets
async def test_the_page_and_its_modules_are_served_and_nothing_else():
    server = GestureServer(ServerConfig(ws_port=0, tcp_port=None, speech=False))
    await server.start()
    try:
        page = await http_get(server.ws_port, "/")
        assert page.startswith("HTTP/1.1 200") and "text/html" in page and '<script type="module"' in page
        assert "Content-Security-Policy: default-src 'self'" in page  # nothing fetched from elsewhere
        module = await http_get(server.ws_port, "/viewer/viewer.js")
        assert module.startswith("HTTP/1.1 200") and "text/javascript" in module
        assert (await http_get(server.ws_port, "/viewer/../config.py")).startswith("HTTP/1.1 404")
        assert (await http_get(server.ws_port, "/viewer/secret")).startswith("HTTP/1.1 404")
        clips = await http_get(server.ws_port, "/clips")  # the page's clip list before any session
        assert clips.startswith("HTTP/1.1 200") and "application/json" in clips
        listed = json.loads(clips.split("\r\n\r\n", 1)[1])["clips"]
        assert [clip["name"] for clip in listed] == [clip["name"] for clip in server.library.describe_clips()]
        assert len(listed) > 5
        humanoid = await http_get(server.ws_port, "/humanoid")  # the avatar's bone maps
        assert humanoid.startswith("HTTP/1.1 200") and "application/json" in humanoid
        maps = json.loads(humanoid.split("\r\n\r\n", 1)[1])["maps"]
        bandai = next(m for m in maps if m["name"] == "bandai-namco")
        assert set(bandai["bones"].values()) <= set(server.library.skeleton.names)
        assert bandai["bones"]["LeftUpperArm"] == "UpperArm_L"
        rigs = {rig["name"]: rig["bones"] for rig in json.loads(humanoid.split("\r\n\r\n", 1)[1])["rigs"]}
        assert rigs["mixamo"]["Hips"] == "mixamorig:Hips" and rigs["ue5-mannequin"]["LeftUpperArm"] == "upperarm_l"
    finally:
        await server.stop()
    for name, _ in FILES.values():
        assert (PAGE_DIR / name).is_file()
    for text in (PAGE_DIR / "index.html", PAGE_DIR / "viewer.js"):  # no CDN, no remote URL
        assert "http://" not in text.read_text() and "https://" not in text.read_text()


class _ServerThread:
    """A real server on port 0 in a thread of its own, so the browser can reach it while
    the test drives Selenium synchronously."""

    def __init__(self, config: ServerConfig) -> None:
        self.config = config
        self.port: int | None = None
        self._ready = threading.Event()
        self._thread = threading.Thread(target=lambda: asyncio.run(self._main()), daemon=True)

    async def _main(self) -> None:
        self.server = GestureServer(self.config)
        await self.server.start()
        self._loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        self.port = self.server.ws_port
        self._ready.set()
        await self._stop.wait()
        await self.server.stop()

    def __enter__(self) -> "_ServerThread":
        self._thread.start()
        assert self._ready.wait(scaled(60))
        return self

    def __exit__(self, *exc) -> None:
        self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(scaled(20))


def _browser(fake_audio: Path | None = None):
    webdriver = pytest.importorskip("selenium.webdriver")
    _require_browser()
    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for flag in ("--headless=new", "--no-sandbox", "--disable-gpu", "--window-size=1100,820",
                 "--use-fake-ui-for-media-stream", "--use-fake-device-for-media-stream",
                 "--autoplay-policy=no-user-gesture-required", "--enable-unsafe-swiftshader"):  # fmt: skip
        options.add_argument(flag)
    if fake_audio is not None:
        options.add_argument(f"--use-file-for-fake-audio-capture={fake_audio}")
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    from selenium.webdriver.chrome.service import Service

    return webdriver.Chrome(options=options, service=Service(executable_path=DRIVER))


def _wait(driver, condition, seconds: float, what: str):
    deadline = time.monotonic() + scaled(seconds)
    while time.monotonic() < deadline:
        value = driver.execute_script(condition)
        if value:
            return value
        time.sleep(0.1)
    raise AssertionError(f"timed out waiting for {what}: {driver.execute_script('return JSON.stringify(window.viewerState)')}")


def _console_errors(driver) -> list[str]:
    return [entry["message"] for entry in driver.get_log("browser") if entry["level"] in ("SEVERE", "ERROR")]


# The share of the canvas that is the mannequin's (its lit blue-grey: blue well above
# red; the background, the grid and the stick figure's thin lines are not, or are few),
# and, against the canvas kept by the call before, the share of those pixels that changed.
_BODY_PIXELS = """
const canvas = document.querySelector('#stage canvas');
const copy = document.createElement('canvas');
copy.width = canvas.width; copy.height = canvas.height;
const context = copy.getContext('2d');
context.drawImage(canvas, 0, 0);
const pixels = context.getImageData(0, 0, copy.width, copy.height).data;
const before = window.bodyPixelsBefore;
let body = 0, changed = 0;
for (let i = 0; i < pixels.length; i += 4) {
  if (pixels[i + 2] - pixels[i] > 30) {
    body += 1;
    let step = 0;
    for (let k = 0; before && k < 3; k++) step += Math.abs(pixels[i + k] - before[i + k]);
    if (step > 12) changed += 1;
  }
}
window.bodyPixelsBefore = pixels;
return [body / (copy.width * copy.height), body ? changed / body : 0];
"""


@pytest.mark.browser
@browser_test
def test_a_clip_session_draws_a_moving_mannequin_and_the_stick_figure_is_a_toggle(tmp_path):
    """The default figure is a body (capsules bound to the served bones, a head with the
    face on it): it fills a good part of the picture and its pixels change as the clip
    plays; the stick figure covers far less; the upper-body camera shows the body larger."""
    from selenium.webdriver.support.ui import Select

    with _ServerThread(ServerConfig(ws_port=0, tcp_port=None, speech=False)) as server:
        driver = _browser()
        try:
            driver.get(f"http://127.0.0.1:{server.port}/")
            driver.find_element("id", "play-clip").click()
            _wait(driver, "return window.viewerState.frames > 20", 20, "clip frames")
            parts = driver.execute_script("return window.viewerState.bodyParts")
            assert parts >= len(server.server.library.skeleton.names) - 2  # a shape for (nearly) every bone
            share, _ = driver.execute_script(_BODY_PIXELS)
            time.sleep(0.7)
            share_later, changed = driver.execute_script(_BODY_PIXELS)
            driver.save_screenshot(str(tmp_path / "mannequin.png"))
            stats = driver.find_element("id", "stats").text
            assert "frames" in stats and "dropped   0" in stats
            assert share > 0.02 and share_later > 0.02, (share, share_later)
            assert changed > 0.05, changed  # the body moved, not only lines
            assert driver.execute_script("return window.viewerState.headOnScreen")  # framed: the head is in the picture
            Select(driver.find_element("id", "figure")).select_by_value("stick")
            time.sleep(0.3)
            stick_share, _ = driver.execute_script(_BODY_PIXELS)
            assert stick_share < 0.3 * share, (stick_share, share)
            Select(driver.find_element("id", "figure")).select_by_value("mannequin")
            Select(driver.find_element("id", "view")).select_by_value("upper")
            time.sleep(0.3)
            upper_share, _ = driver.execute_script(_BODY_PIXELS)
            driver.save_screenshot(str(tmp_path / "upper.png"))
            assert upper_share > 1.5 * share, (upper_share, share)
            assert driver.execute_script("return window.viewerState.headOnScreen")
            assert _console_errors(driver) == []
        finally:
            driver.quit()


def _play_speech_file(driver) -> None:
    """The page streams the speech fixture through its file picker, at real time."""
    driver.find_element("id", "wav").send_keys(str(FIXTURES / "speech_hello.wav"))
    driver.find_element("id", "play-wav").click()
    _wait(driver, "return window.viewerState.ready && window.viewerState.ready.source === 'speech'", 30, "speech")


def _avatar_follows_a_clip(driver, port: int, avatar_file: Path) -> None:
    """Open the page, play a clip, open ``avatar_file`` with the file picker: its 17
    humanoid bones are bound through the bundled map and the 12 with a bone after them
    point where the served bones point (world space, within 5 deg) over a second."""
    driver.get(f"http://127.0.0.1:{port}/")
    driver.find_element("id", "play-clip").click()
    _wait(driver, "return window.viewerState.frames > 10", 20, "clip frames")
    driver.find_element("id", "avatar").send_keys(str(avatar_file))
    _wait(driver, "return window.viewerState.avatar && window.viewerState.avatar.bones", 20, "the avatar")
    avatar = driver.execute_script("return window.viewerState.avatar")
    assert avatar["bones"] == 17 and avatar["map"] == "bandai-namco", avatar
    worst = []
    for _ in range(10):  # over a second of the clip
        errors = driver.execute_script("return window.avatarDirectionErrors()")
        assert len(errors) == 12, errors  # every bone with a bone after it
        worst.append(max(errors.values()))
        time.sleep(0.1)
    assert max(worst) < 5.0, (worst, errors)


@pytest.mark.browser
@browser_test
def test_a_vrm_avatar_follows_the_served_bones_and_its_mouth_the_jaw(tmp_path):
    """A VRM written by the test (tests/vrm_builder.py: a T-pose rig whose nodes' local
    axes are turned at random, so copied local rotations would bend it wrongly) is opened
    with the page's file picker: its humanoid bones point where the served bones point
    (world space, within 5 deg) while a clip plays, and in a speech session its ``aa``
    expression follows the face's jaw."""
    from tests.vrm_builder import write_vrm

    avatar_file = write_vrm(tmp_path / "test-avatar.vrm")
    with _ServerThread(ServerConfig(ws_port=0, tcp_port=None, inference="thread")) as server:
        driver = _browser()
        try:
            _avatar_follows_a_clip(driver, server.port, avatar_file)
            driver.save_screenshot(str(tmp_path / "avatar-clip.png"))
            _play_speech_file(driver)
            pairs = []
            deadline = time.monotonic() + scaled(6)
            while time.monotonic() < deadline:
                state = driver.execute_script("return [window.viewerState.face, window.viewerState.avatar]")
                if state[0] is not None:
                    pairs.append((state[0]["aperture"], state[1]["aa"]))
                time.sleep(0.05)
            assert len(pairs) > 20
            assert max(aa for _, aa in pairs) > 0.15, pairs  # the mouth opens with the voice
            # aa is the jaw's aperture (the same frame's, sampled together: allow a frame between)
            assert np.corrcoef(*zip(*pairs, strict=True))[0, 1] > 0.9, pairs
            errors = driver.execute_script("return window.avatarDirectionErrors()")
            assert max(errors.values()) < 5.0, errors
            driver.save_screenshot(str(tmp_path / "avatar-speech.png"))
            # A perfect-sync avatar (an ARKit-named jawOpen of its own) takes the curve as it
            # is, and its aa preset is left alone.
            driver.find_element("id", "avatar").send_keys(str(write_vrm(tmp_path / "sync.vrm", perfect_sync=True)))
            driver.find_element("id", "play-wav").click()  # the file again, from its start
            _wait(driver, "return window.viewerState.avatar && window.viewerState.avatar.perfectSync === 1", 30, "sync")
            synced = []
            deadline = time.monotonic() + scaled(6)
            while time.monotonic() < deadline:
                state = driver.execute_script("return window.viewerState.avatar")
                synced.append((state.get("jawOpen") or 0, state.get("aa") or 0))  # none until its curves come
                time.sleep(0.05)
            assert max(jaw for jaw, _ in synced) > 0.1 and max(aa for _, aa in synced) == 0, synced
            assert _console_errors(driver) == []
        finally:
            driver.quit()


@pytest.mark.browser
@browser_test
def test_a_vrm_0x_avatar_facing_back_is_turned_round_and_follows_the_served_bones(tmp_path):
    """A VRM 0.x file (the same test rig, its humanoid in the 0.x extension, facing -Z as
    0.x avatars do): three-vrm reads it, the page turns it to face +Z, and its bones point
    where the served bones point (within 5 deg) while a clip plays and its A follows the jaw."""
    from tests.vrm_builder import write_vrm

    avatar_file = write_vrm(tmp_path / "test-avatar-0x.vrm", seed=3, vrm0=True)
    with _ServerThread(ServerConfig(ws_port=0, tcp_port=None, inference="thread")) as server:
        driver = _browser()
        try:
            _avatar_follows_a_clip(driver, server.port, avatar_file)
            driver.save_screenshot(str(tmp_path / "avatar-0x-clip.png"))
            _play_speech_file(driver)
            opened = 0.0
            deadline = time.monotonic() + scaled(6)
            while time.monotonic() < deadline:
                opened = max(opened, driver.execute_script("return window.viewerState.avatar").get("aa") or 0.0)
                time.sleep(0.05)
            assert opened > 0.15  # the 0.x A preset, driven as 1.0's aa is
            assert _console_errors(driver) == []
        finally:
            driver.quit()


@pytest.mark.browser
@browser_test
def test_a_plain_gltf_humanoid_with_mixamo_names_follows_the_served_bones(tmp_path):
    """A glTF without a VRM extension whose bones are named as Mixamo's rig (the test rig,
    its local axes turned at random): the page finds its humanoid bones by the names of
    the server's rigs (GET /humanoid, with three.js's node-name sanitising) and drives its
    raw bones, rest-pose aware, within 5 deg."""
    from gesturestream.models.motion.skeleton_map import TargetSkeleton
    from tests.vrm_builder import SKELETON, write_vrm

    mixamo = TargetSkeleton.preset("mixamo").humanoid.bones
    names = {bone: mixamo[bone[0].upper() + bone[1:]] for bone in SKELETON}
    assert names["hips"] == "mixamorig:Hips"
    avatar_file = write_vrm(tmp_path / "mixamo-named.glb", seed=6, plain_names=names)
    with _ServerThread(ServerConfig(ws_port=0, tcp_port=None, inference="thread")) as server:
        driver = _browser()
        try:
            _avatar_follows_a_clip(driver, server.port, avatar_file)
            assert "mixamo" in driver.execute_script("return window.viewerState.avatar.name")
            assert _console_errors(driver) == []
        finally:
            driver.quit()


def _speech_session_hand_path(fake_audio: Path, seconds: float, screenshot: Path | None = None):
    """How far the right hand travelled in ``seconds`` of a microphone session, the
    frames that came, the console's errors, and the face's mouth apertures, sampled
    every 0.1 s."""
    with _ServerThread(ServerConfig(ws_port=0, tcp_port=None, inference="thread")) as server:
        driver = _browser(fake_audio)
        try:
            driver.get(f"http://127.0.0.1:{server.port}/")
            driver.find_element("id", "microphone").click()
            _wait(driver, "return window.viewerState.frames > 30", 40, "speech frames")
            start_path = driver.execute_script("return window.viewerState.handPathM")
            start_frames = driver.execute_script("return window.viewerState.frames")
            apertures = []
            deadline = time.monotonic() + seconds
            while time.monotonic() < deadline:
                face = driver.execute_script("return window.viewerState.face")
                apertures.append(face["aperture"] if face else None)
                time.sleep(0.1)
            if screenshot is not None:
                driver.save_screenshot(str(screenshot))
            path = driver.execute_script("return window.viewerState.handPathM") - start_path
            frames = driver.execute_script("return window.viewerState.frames") - start_frames
            return path, frames, _console_errors(driver), apertures
        finally:
            driver.quit()


@pytest.mark.browser
@browser_test
def test_a_speech_session_from_the_microphone_moves_with_the_voice(tmp_path):
    """Chromium's fake microphone plays a WAV file in a loop: a spoken sentence (the
    fixture's, looped) moves the hands, silence much less."""
    _require_browser()
    with wave.open(str(FIXTURES / "speech_hello.wav")) as source:
        rate = source.getframerate()
        speech = np.frombuffer(source.readframes(source.getnframes()), "<i2").astype(np.float32) / 32768
    rows = [line.split("\t") for line in (FIXTURES / "speech_hello.tsv").read_text().splitlines() if line.strip()]
    spoken = speech[int(float(rows[0][0]) * rate) : int(float(rows[-1][1]) * rate)]  # the sentence, no pauses around it
    speech_file, silence_file = tmp_path / "speech.wav", tmp_path / "silence.wav"
    write_wav_pcm16(speech_file, np.tile(spoken, 6), rate)
    write_wav_pcm16(silence_file, np.zeros(len(spoken) * 6, np.float32), rate)
    speech_path, speech_frames, speech_errors, speech_mouth = _speech_session_hand_path(
        speech_file, 4.0, tmp_path / "speaking.png"
    )
    silence_path, silence_frames, silence_errors, silence_mouth = _speech_session_hand_path(silence_file, 4.0)
    assert speech_errors == [] and silence_errors == []
    assert speech_frames > 90 and silence_frames > 90  # ~30 fps for the 4 s
    assert speech_path > 2.0 * silence_path, (speech_path, silence_path)
    # The face is drawn (the session has curves) and its mouth opens with the voice only.
    assert None not in speech_mouth and None not in silence_mouth
    assert max(speech_mouth) > 0.15 and max(silence_mouth) < 0.05, (speech_mouth, silence_mouth)


@pytest.mark.browser
@browser_test
@pytest.mark.parametrize("kind", ["wav", "flac"])
def test_an_audio_file_played_through_the_page_streams_speech(tmp_path, kind):
    """The page's file input takes what the browser decodes: the WAV fixture, and 5 s of
    it as FLAC."""
    _require_browser()
    path = FIXTURES / "speech_hello.wav"
    if kind == "flac":
        import soundfile

        samples, rate = soundfile.read(path, dtype="int16")
        path = tmp_path / "speech.flac"
        soundfile.write(path, samples[: 5 * rate], rate, subtype="PCM_16")
    with _ServerThread(ServerConfig(ws_port=0, tcp_port=None, inference="thread")) as server:
        driver = _browser()
        try:
            driver.get(f"http://127.0.0.1:{server.port}/")
            driver.find_element("id", "wav").send_keys(str(path))
            driver.find_element("id", "play-wav").click()
            _wait(driver, "return window.viewerState.frames > 60", 40, f"frames from the {kind} file")
            ready = driver.execute_script("return window.viewerState.ready")
            assert ready["source"] == "speech" and ready["model"]["words_wait_s"] == 0
            assert _console_errors(driver) == []
        finally:
            driver.quit()


@pytest.mark.browser
@browser_test
def test_the_page_lists_every_clip_before_any_session():
    with _ServerThread(ServerConfig(ws_port=0, tcp_port=None, speech=False)) as server:
        driver = _browser()
        try:
            driver.get(f"http://127.0.0.1:{server.port}/")
            count = "return document.getElementById('clip').options.length"
            _wait(driver, f"{count} > 1", 10, "the clip list")
            names = driver.execute_script("return [...document.getElementById('clip').options].map((o) => o.value)")
            assert names == [clip["name"] for clip in server.server.library.describe_clips()]
            assert driver.execute_script("return window.viewerState.frames") == 0  # no session was needed
            assert _console_errors(driver) == []
        finally:
            driver.quit()
