"""The client's speech inputs: wav and GENEA TSV readers, and the client command
streaming a wav to a server with the bundled model."""

import asyncio
import wave

import numpy as np
import pytest

from gesturestream.tools.cli import main
from gesturestream.tools.client.run import read_speech_pcm16, read_words_tsv


def write_wav(path, samples: np.ndarray, rate: int, channels: int) -> None:
    with wave.open(str(path), "wb") as writer:
        writer.setnchannels(channels)
        writer.setsampwidth(2)
        writer.setframerate(rate)
        writer.writeframes(samples.astype("<i2").tobytes())


@pytest.mark.unit
def test_wav_reader_mixes_stereo_to_mono(tmp_path):
    left = np.full(1600, 1000, dtype=np.int16)
    right = np.full(1600, 3000, dtype=np.int16)
    write_wav(tmp_path / "s.wav", np.stack([left, right], axis=1).ravel(), 16000, 2)
    pcm, rate = read_speech_pcm16(tmp_path / "s.wav")
    assert rate == 16000
    samples = np.frombuffer(pcm, dtype="<i2")
    assert samples.shape == (1600,) and np.all(samples == 2000)


@pytest.mark.unit
def test_genea_tsv_reader(tmp_path):
    (tmp_path / "w.tsv").write_text("0.10\t0.42\thello\n\n0.50\t0.91\tworld\n")
    assert read_words_tsv(tmp_path / "w.tsv") == [
        {"word": "hello", "start_s": 0.10, "end_s": 0.42},
        {"word": "world", "start_s": 0.50, "end_s": 0.91},
    ]


@pytest.mark.sockets
async def test_client_streams_a_wav_and_gets_exactly_its_frames(tmp_path, ws_url, capsys):
    import json

    from gesturestream.models.motion.bvh import read_bvh

    tone = (3000 * np.sin(2 * np.pi * 220 * np.arange(44100) / 44100)).astype(np.int16)  # 1 s at 44.1 kHz
    write_wav(tmp_path / "t.wav", np.stack([tone, tone], axis=1).ravel(), 44100, 2)
    (tmp_path / "t.tsv").write_text("0.1\t0.3\thi\n")
    args = ["client", "--url", ws_url, "--wav", str(tmp_path / "t.wav"), "--words", str(tmp_path / "t.tsv")]
    code = await asyncio.to_thread(main, [*args, "--speaker", "2", "--bvh", str(tmp_path / "out.bvh")])
    assert code == 0
    stats = json.loads(capsys.readouterr().out)
    assert stats["frames"] == 30 and stats["end"]["reason"] == "client_end"
    assert read_bvh(tmp_path / "out.bvh").frame_count == 30
