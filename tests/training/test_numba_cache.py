"""librosa's numba cache on a fresh install (issue 15, item 7): processes that start
together on an empty cache must not leave it broken for a later process. Reproduced
before the fix: four processes resampling with librosa at once on an empty
NUMBA_CACHE_DIR, then a fifth calling onset_detect: SIGSEGV in 2 of 2 trials (numba
issue 10128). The test does exactly that with the project's import path."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = [pytest.mark.slow, pytest.mark.system]  # processes racing on a cold numba cache: ~2 min

ROOT = Path(__file__).resolve().parents[2]

OURS = (
    "from gesturestream.models.speech.audio_features import import_librosa\n"
    "import numpy as np\n"
    "librosa = import_librosa('core.audio')\n"
    "y = np.random.default_rng(1).standard_normal(48000).astype('float32')\n"
    "librosa.resample(y, orig_sr=22050, target_sr=16000, res_type='soxr_hq')\n"
    "from gesturestream.training.metrics import audio_beats\n"
    "audio_beats(np.random.default_rng(2).standard_normal((600, 64)).astype('float32'), 60.0)\n"
)
ANYONES = (
    "import numpy as np, librosa\n"
    "y = np.random.default_rng(0).standard_normal(48000).astype('float32')\n"
    "librosa.onset.onset_detect(y=y, sr=16000)\n"
    "librosa.beat.beat_track(y=y, sr=16000)\n"
)


def test_processes_starting_together_on_an_empty_numba_cache_leave_it_sound(tmp_path):
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "numba-cache")}
    racers = [subprocess.Popen([sys.executable, "-c", OURS], cwd=ROOT, env=env, stderr=subprocess.PIPE) for _ in range(4)]
    for racer in racers:
        _, stderr = racer.communicate(timeout=600)
        assert racer.returncode == 0, stderr.decode()[-2000:]
    later = subprocess.run([sys.executable, "-c", ANYONES], cwd=ROOT, env=env, capture_output=True, timeout=600)
    assert later.returncode == 0, f"rc {later.returncode}: {later.stderr.decode()[-2000:]}"
