"""The demo corpus builder, --tiny, on the bundled capture: real Piper and eSpeak NG
speech, composed motion, the GENEA layout that the feature store reads unchanged."""

import hashlib
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from gesturestream.models.dataset.feature_store import FeatureStore, build_feature_store
from gesturestream.models.dataset.genea import load_take, read_split
from gesturestream.models.motion.bvh import read_bvh
from gesturestream.models.motion.clips import BUNDLED_CLIP_DIR
from gesturestream.tools.corpus.build import SPEAKERS, build_corpus
from gesturestream.tools.corpus.speech import EspeakSpeaker, PiperSpeaker

pytestmark = [pytest.mark.slow, pytest.mark.training]  # builds corpora with the real synthesizers: ~2 min


def bundled_capture(directory: Path) -> Path:
    """The bundled clips under their original Bandai Namco names (models/clips/README.md)."""
    readme = (BUNDLED_CLIP_DIR / "README.md").read_text()
    for short, original in re.findall(r"\| `(\w+)` \| `([\w.-]+)\.bvh` \|", readme):
        shutil.copy(BUNDLED_CLIP_DIR / f"{short}.bvh", directory / f"{original}.bvh")
    return directory


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("demo")
    motion = bundled_capture(tmp_path_factory.mktemp("capture"))
    report = build_corpus(
        root / "corpus", motion, minutes=len(SPEAKERS) * 8 / 60, seed=1, take_seconds=8.0, gesture_timing="stroke"
    )
    return root, motion, report


@pytest.fixture(scope="module")
def tiny_store(tiny):
    root, _, _ = tiny
    return FeatureStore(build_feature_store(root / "corpus", root / "store"))


def test_layout_speakers_and_report(tiny):
    root, _, report = tiny
    corpus = root / "corpus"
    takes = read_split(corpus, "trn") + read_split(corpus, "val")
    assert len(takes) == len(SPEAKERS) and {t.speaker for t in takes} == set(range(8))
    assert {t.split for t in takes} == {"trn", "val"}
    assert report["takes"] == 8 and set(report["minutes_per_speaker"]) == {str(i) for i in range(8)}
    assert 0.05 < report["silence_ratio"] < 0.9
    assert sum(report["gesture_counts"].values()) > 0
    for take in takes:
        data = load_take(take, 16000)
        assert data.motion is not None and data.motion.skeleton.joint_count == 22
        assert abs(data.duration_s - data.motion.frame_count / 30) < 1e-6
        assert data.words and all(0 <= w.start_s < w.end_s <= data.duration_s + 1e-3 for w in data.words)


def test_word_timings_put_the_gaps_in_quiet(tiny):
    _, _, report = tiny
    # Energy inside words over energy in the gaps between them.
    assert report["word_timing_energy_words_over_gaps_db_median"] > 8


def test_blends_do_not_pop_or_slide(tiny):
    _, _, report = tiny
    # Fades and eased playback keep blend windows within the capture's own motion.
    assert report["blend_max_velocity_change_cm"] < 1.25 * report["capture_velocity_change_max_cm"]
    assert report["blend_max_step_cm"] < 1.25 * report["capture_step_max_cm"]
    assert report["foot_slide_at_blends_cm_s_median"] <= report["foot_slide_elsewhere_cm_s_median"] + 0.5


def test_idle_is_living_not_frozen(tiny):
    root, _, _ = tiny
    take = read_split(root / "corpus", "trn")[0]
    motion = read_bvh(take.bvh_path)
    rotations = motion.local_rotations()
    # Every second of the take has some motion (no frozen pose) ...
    change = np.abs(np.diff(rotations, axis=0)).max(axis=(1, 2))
    per_second = change[: len(change) // 30 * 30].reshape(-1, 30).max(axis=1)
    assert np.all(per_second > 1e-4)


def test_the_feature_store_reads_the_corpus_unchanged(tiny):
    root, _, report = tiny
    store = FeatureStore(build_feature_store(root / "corpus", root / "store"))
    assert store.layout.dim == 3 + 6 * 21
    assert {t["speaker"] for t in store.takes} == set(range(8))
    assert store.meta["vocabulary"]
    # The placed lexical gestures travel with each take: one per trigger word that got
    # one, its stroke 0.05 s after that word's onset.
    from gesturestream.models.dataset.gesture_words import TRIGGERS

    placed = [g for t in store.takes for g in t["gestures"]]
    lexical_kinds = {k: n for k, n in report["gesture_counts"].items() if k != "beat"}
    assert 0 < len(placed) <= sum(lexical_kinds.values())
    vocabulary = store.meta["vocabulary"]
    for index, take in enumerate(store.takes):
        ids = store.word_ids(index)
        for stroke, kind, word in take["gestures"]:
            assert TRIGGERS[word] == kind
            onset = stroke - round(0.05 * 30)
            near = {vocabulary[i].strip(".,!?;:'\"").lower() for i in ids[max(0, onset - 1) : onset + 2] if i >= 0}
            assert word in near


def test_deterministic_for_a_seed(tiny, tmp_path):
    root, motion, _ = tiny
    build_corpus(tmp_path / "again", motion, minutes=len(SPEAKERS) * 8 / 60, seed=1, take_seconds=8.0, gesture_timing="stroke")

    def digest(directory: Path) -> dict[str, str]:
        return {
            str(p.relative_to(directory)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(directory.rglob("*"))
            if p.is_file() and p.suffix in (".wav", ".tsv", ".bvh", ".csv")
        }

    assert digest(root / "corpus") == digest(tmp_path / "again")


def test_synthesizers_give_word_timings():
    for speaker in (PiperSpeaker(1.0), EspeakSpeaker("en-us+m3", 160, 50)):
        utterance = speaker.say("Hello there, thank you for coming.")
        assert utterance is not None
        assert [w[2] for w in utterance.words] == ["Hello", "there", "thank", "you", "for", "coming"]
        starts = [w[0] for w in utterance.words]
        assert starts == sorted(starts) and utterance.words[-1][1] <= utterance.duration_s + 1e-6


def test_trigger_check_scores_only_the_gestures_the_corpus_placed(tiny_store):
    """The evaluation's trigger-word rows are the placed lexical gestures, labelled with
    their kind; trigger words that got no gesture are in neither class."""
    pytest.importorskip("torch")  # training.evaluate lives in the train extra
    from gesturestream.models.dataset.gesture_words import TRIGGERS
    from gesturestream.models.motion.skeleton import forward_kinematics
    from gesturestream.training.data import word_onsets
    from gesturestream.training.evaluate import Evaluation, Motion

    store = tiny_store
    evaluation = Evaluation(store, None, None, 1)  # type: ignore[arg-type]  # no model needed for the rows
    takes = evaluation.val.takes + evaluation.train.takes
    motions = []
    for take in takes:
        translations, rotations = store.layout.decode(store.denormalise_motion(take.motion))
        positions, _ = forward_kinematics(store.layout.skeleton.parents, translations, rotations)
        motions.append(Motion(translations, rotations, positions))
    annotated = evaluation._annotated_onsets(takes)
    assert annotated is not None
    rows = evaluation._word_windows(takes, motions, annotated)
    scored = [kind for _, kind, _ in rows if kind != "other"]
    placed = {t["name"]: t["gestures"] for t in store.takes}
    trigger_onsets = 0
    for take in takes:
        ids = take.word_ids
        words = [store.meta["vocabulary"][int(ids[o])].strip(".,!?;:'\"").lower() for o in word_onsets(ids)]
        trigger_onsets += sum(1 for w in words if w in TRIGGERS)
    assert 0 < len(scored) <= sum(len(g) for g in placed.values())
    assert len(scored) < trigger_onsets  # some trigger words got no gesture and are left out
    assert set(scored) <= {kind for g in placed.values() for _, kind, _ in g}


def test_gestures_can_begin_with_their_word(tiny, tmp_path):
    """--gesture-timing start: each placed lexical gesture begins 0.05 s after its word's
    onset (the annotation's fourth column), so its stroke comes later; the evaluation
    scores it at that word."""
    pytest.importorskip("torch")
    from gesturestream.training.evaluate import Evaluation

    _, motion, _ = tiny
    out = tmp_path / "start"
    build_corpus(out, motion, minutes=len(SPEAKERS) * 8 / 60, seed=1, take_seconds=8.0)  # the default: start
    rows = [line.split("\t") for path in sorted(out.glob("*/gestures/*.tsv")) for line in path.read_text().splitlines()]
    assert rows and all(len(r) == 4 for r in rows)
    onsets = {
        path.stem: {round(float(line.split("\t")[0]), 3) for line in path.read_text().splitlines()}
        for path in out.glob("*/tsv/*.tsv")
    }
    for path in out.glob("*/gestures/*.tsv"):
        for stroke, _, _, cue in (line.split("\t") for line in path.read_text().splitlines()):
            assert float(cue) in onsets[path.stem]  # a word's onset
            assert float(stroke) > float(cue) + 0.05  # the gesture's own preparation comes first
    store = FeatureStore(build_feature_store(out, tmp_path / "store"))
    evaluation = Evaluation(store, None, None, 1)  # type: ignore[arg-type]
    takes = evaluation.val.takes + evaluation.train.takes
    annotated = evaluation._annotated_onsets(takes)
    assert annotated is not None
    entries = {t["name"]: t for t in store.takes}
    for take, onset_kinds in zip(takes, annotated, strict=True):
        assert set(onset_kinds) == {cue for _, _, _, cue in entries[take.name]["gestures"]}


def test_training_batches_label_the_window_after_each_placed_gesture(tiny_store, tmp_path):
    """Training sees each placed gesture as its kind over the GESTURE_WINDOW_S after the
    onset the evaluation scores it at, and nothing elsewhere; one generator step trains
    the gesture-kind head on those labels."""
    pytest.importorskip("torch")
    from gesturestream.training.data import GESTURE_WINDOW_S, TrainingData, gesture_onsets

    data = TrainingData(tiny_store, "train")
    placed = {t["name"]: t["gestures"] for t in tiny_store.takes}
    assert data.gesture_kinds == sorted({kind for g in placed.values() for _, kind, _ in g})
    window = round(GESTURE_WINDOW_S * data.fps)
    labelled = 0
    for take in data.takes:
        expected = np.zeros(take.motion.shape[0], np.int64)
        for onset, kind in sorted(gesture_onsets(placed[take.name], take.word_ids).items()):
            expected[onset : onset + window] = 1 + data.gesture_kinds.index(kind)
        np.testing.assert_array_equal(take.gesture_kind, expected)
        labelled += int((take.gesture_kind > 0).sum())
    assert 0 < labelled < sum(t.motion.shape[0] for t in data.takes)
    batch = data.sample(np.random.default_rng(0), 4, 60)
    assert batch["gesture_kind"].shape == (4, 60)

    import torch

    from gesturestream.training.config import ModelConfig, TrainConfig
    from gesturestream.training.train import Trainer

    small = ModelConfig(d_model=32, heads=2, layers=1, ff_size=64, lookahead_frames=3)
    trainer = Trainer(tiny_store.directory, tmp_path, small, TrainConfig(batch=2, frames=60, semantic_steps=0))
    assert trainer.gesture_head.out_features == 1 + len(data.gesture_kinds)
    before = trainer.gesture_head.weight.detach().clone()
    record = trainer.generator_step(0, 10)
    assert record["gesture_kind"] > 0 and not torch.equal(before, trainer.gesture_head.weight)
