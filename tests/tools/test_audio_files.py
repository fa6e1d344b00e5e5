"""Any audio file a user has (issue 31): one decoder (libsndfile via soundfile) for WAV
of every bit depth, float WAV, FLAC, OGG/Vorbis and MP3, mono or stereo, 8-48 kHz; the
same rates offline and live; one clear line for what it cannot read.

The files are made here from the shipped speech fixture with libsndfile's own encoders;
the reference for what a decoder should return is the fixture's 16-bit samples."""

import argparse
import asyncio
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import soundfile

from gesturestream.models.motion.bvh import read_bvh
from gesturestream.models.speech.audio_files import AudioFileError, read_audio_file
from gesturestream.tools.client.speech_files import read_speech_file, session_rate_for
from gesturestream.tools.commands import generate
from gesturestream.tools.errors import CommandError
from tests.conftest import FIXTURES

ROOT = Path(__file__).resolve().parents[2]
SPEECH = FIXTURES / "speech_hello.wav"  # 22.05 kHz, 16-bit mono


@pytest.fixture(scope="module")
def speech() -> tuple[np.ndarray, int]:
    samples, rate = soundfile.read(SPEECH, dtype="int16")
    return samples, rate


# (format, subtype, worst sample error against the 16-bit original, in 16-bit steps)
ENCODINGS = [
    ("WAV", "PCM_U8", 256.0),
    ("WAV", "PCM_16", 0.0),
    ("WAV", "PCM_24", 0.0),
    ("WAV", "PCM_32", 0.0),
    ("WAV", "FLOAT", 0.0),
    ("WAV", "DOUBLE", 0.0),
    ("FLAC", "PCM_16", 0.0),
    ("FLAC", "PCM_24", 0.0),
]


@pytest.mark.unit
@pytest.mark.parametrize(("container", "subtype", "max_error"), ENCODINGS, ids=[f"{c}-{s}" for c, s, _ in ENCODINGS])
def test_lossless_and_wav_files_decode_to_the_samples_written(tmp_path, speech, container, subtype, max_error):
    samples, rate = speech
    path = tmp_path / f"speech.{container.lower()}"
    soundfile.write(path, samples.astype(np.float64) / 32768.0, rate, format=container, subtype=subtype)
    decoded = read_audio_file(path)
    assert decoded.sample_rate_hz == rate and decoded.channels == 1
    error = np.abs(np.frombuffer(decoded.pcm_s16le(), "<i2").astype(np.int32) - samples.astype(np.int32))
    assert decoded.samples.shape == samples.shape
    assert error.max() <= max_error, error.max()


@pytest.mark.unit
@pytest.mark.parametrize(("container", "subtype"), [("OGG", "VORBIS"), ("MP3", "MPEG_LAYER_III")], ids=["ogg", "mp3"])
def test_lossy_files_decode_to_the_same_voice(tmp_path, speech, container, subtype):
    """Lossy codecs change samples (and MP3 adds its encoder delay): the decoded voice
    keeps the original's loudness envelope (r > 0.95 on 20 ms frames) and length."""
    samples, rate = speech
    path = tmp_path / f"speech.{container.lower()}"
    soundfile.write(path, samples / 32768.0, rate, format=container, subtype=subtype)
    decoded = read_audio_file(path)
    assert decoded.sample_rate_hz == rate
    assert abs(decoded.samples.size - samples.size) < 0.05 * rate  # under 50 ms apart
    hop = rate // 50

    def envelope(x: np.ndarray) -> np.ndarray:
        frames = x[: len(x) // hop * hop].reshape(-1, hop)
        return np.sqrt((frames.astype(np.float64) ** 2).mean(axis=1))

    ours, original = envelope(decoded.samples), envelope(samples / 32768.0)
    n = min(len(ours), len(original))
    best = max(np.corrcoef(ours[shift:n], original[: n - shift])[0, 1] for shift in range(4))  # MP3's delay: < 80 ms
    assert best > 0.95, best


@pytest.mark.unit
def test_stereo_is_mixed_to_mono(tmp_path):
    left, right = np.full(1600, 0.25), np.full(1600, -0.75)
    soundfile.write(tmp_path / "s.flac", np.stack([left, right], axis=1), 16000, subtype="PCM_16")
    decoded = read_audio_file(tmp_path / "s.flac")
    assert decoded.channels == 2 and decoded.samples.shape == (1600,)
    assert np.allclose(decoded.samples, -0.25, atol=1e-4)


@pytest.mark.unit
def test_what_cannot_be_read_is_one_clear_error(tmp_path):
    (tmp_path / "notes.wav").write_text("these are my notes, not audio\n")
    with pytest.raises(AudioFileError, match=r"cannot read it as audio .*readable: WAV .*FLAC.*OGG.*MP3"):
        read_audio_file(tmp_path / "notes.wav")
    with pytest.raises(AudioFileError, match="no such audio file"):
        read_audio_file(tmp_path / "missing.wav")
    soundfile.write(tmp_path / "empty.wav", np.zeros(0), 16000)
    with pytest.raises(AudioFileError, match="no audio samples"):
        read_audio_file(tmp_path / "empty.wav")


@pytest.mark.unit
def test_rates_the_protocol_lacks_are_resampled_the_same_way_live_and_offline(tmp_path):
    """96 kHz goes to 48 kHz, 11.025 kHz to 16 kHz (the next rate a session takes);
    under 8 kHz is refused. `client` and `generate` both read through read_speech_file."""
    assert session_rate_for(96000) == 48000 and session_rate_for(11025) == 16000 and session_rate_for(22050) == 22050
    tone = 0.3 * np.sin(2 * np.pi * 440 * np.arange(96000) / 96000)
    soundfile.write(tmp_path / "studio.wav", tone, 96000, subtype="PCM_24")
    decoded = read_speech_file(tmp_path / "studio.wav", quiet=True)
    assert decoded.sample_rate_hz == 48000 and decoded.samples.size == 48000
    expected = 0.3 * np.sin(2 * np.pi * 440 * np.arange(48000) / 48000)
    assert np.abs(decoded.samples[100:-100] - expected[100:-100]).max() < 1e-3
    soundfile.write(tmp_path / "phone.wav", tone[:6000], 6000)
    with pytest.raises(CommandError, match="6000 Hz is below the lowest rate"):
        read_speech_file(tmp_path / "phone.wav")


@pytest.mark.sockets
@pytest.mark.slow
def test_generate_gives_the_same_motion_for_a_flac_as_for_its_wav(tmp_path, tiny_model):
    """FLAC is lossless: the same samples, so the same BVH byte for byte; an OGG of the
    same speech gives the same number of frames."""
    samples, rate = soundfile.read(SPEECH, dtype="int16")
    soundfile.write(tmp_path / "speech.flac", samples, rate, subtype="PCM_16")
    soundfile.write(tmp_path / "speech.ogg", samples / 32768.0, rate, format="OGG", subtype="VORBIS")
    parser = argparse.ArgumentParser()
    generate.add_arguments(parser)
    outputs = {}
    for name, source in (("wav", SPEECH), ("flac", tmp_path / "speech.flac"), ("ogg", tmp_path / "speech.ogg")):
        outputs[name] = tmp_path / f"{name}.bvh"
        argv = [str(source), "-o", str(outputs[name]), "--model", str(tiny_model["model"]), "--speaker", "2"]
        assert generate.run(parser.parse_args(argv)) == 0
    assert outputs["flac"].read_bytes() == outputs["wav"].read_bytes()
    assert read_bvh(outputs["ogg"]).frame_count == read_bvh(outputs["wav"]).frame_count


@pytest.mark.sockets
@pytest.mark.slow
async def test_the_client_streams_an_mp3_to_a_server(tmp_path, speech_server):
    samples, rate = soundfile.read(SPEECH, dtype="int16")
    stereo = np.stack([samples, samples], axis=1) / 32768.0
    soundfile.write(tmp_path / "speech.mp3", stereo, rate, format="MP3", subtype="MPEG_LAYER_III")
    url = f"ws://127.0.0.1:{speech_server.ws_port}/"
    command = [sys.executable, "-m", "gesturestream.tools.cli", "client", "--url", url, "--asap"]
    result = await asyncio.to_thread(  # the server runs on this test's loop
        subprocess.run, [*command, "--wav", str(tmp_path / "speech.mp3"), "--bvh", str(tmp_path / "mp3.bvh")],
        capture_output=True, text=True, timeout=120, cwd=ROOT,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    decoded = read_audio_file(tmp_path / "speech.mp3")
    assert read_bvh(tmp_path / "mp3.bvh").frame_count == decoded.samples.size * 30 // rate
