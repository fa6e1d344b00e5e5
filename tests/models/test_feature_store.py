"""GENEA 2022 reader and feature store on tiny generated corpora in both skeletons."""

import json
import os

import numpy as np
import pytest

from gesturestream.models.dataset.feature_store import FeatureStore, FeatureStoreConfig, build_feature_store
from gesturestream.models.dataset.genea import load_take, read_split, read_words
from gesturestream.models.motion.skeleton import forward_kinematics
from gesturestream.models.speech.audio_features import AudioFeatureConfig, AudioFeatureExtractor
from gesturestream.models.speech.word_vectors import WordVectors
from gesturestream.tools.cli import main
from tests.corpus_helpers import make_corpus

pytestmark = pytest.mark.unit


@pytest.fixture(scope="module", params=["bandai", "genea"])
def store(request, tmp_path_factory):
    root = tmp_path_factory.mktemp(f"corpus_{request.param}")
    corpus = make_corpus(root / "corpus", request.param)
    return request.param, corpus, FeatureStore(build_feature_store(corpus, root / "store"))


def test_reader_trims_mixes_resamples_and_splits_phrases(tmp_path):
    corpus = make_corpus(tmp_path / "c", "bandai")
    takes = read_split(corpus, "trn")
    assert [t.name for t in takes] == ["trn_a", "trn_b", "trn_c"]
    assert [t.speaker for t in takes] == [0, 1, 0] and [t.has_fingers for t in takes] == [False, True, False]
    stereo_22k = load_take(takes[1], 16000)  # written at 22.05 kHz
    assert stereo_22k.sample_rate_hz == 16000
    assert stereo_22k.motion is not None
    assert stereo_22k.duration_s == stereo_22k.motion.frame_count / 30  # audio was 0.7 s longer
    assert stereo_22k.audio.size == round(stereo_22k.duration_s * 16000)
    stereo = load_take(takes[2], 16000)
    assert stereo.audio.ndim == 1
    words = read_words(takes[0].tsv_path)
    assert [w.word for w in words] == ["hello", "there", "thank", "you"]
    assert (words[2].start_s, words[2].end_s, words[3].end_s) == (1.2, 1.5, 1.8)


def test_layout_is_root_position_plus_6d_of_the_other_joints(store):
    skeleton_kind, _, feature_store = store
    joints = 22 if skeleton_kind == "bandai" else 83
    assert feature_store.layout.dim == 3 + 6 * (joints - 1) == feature_store.meta["motion_dim"]
    assert feature_store.layout.translation_joint == 1
    motion = feature_store.motion(0)
    assert motion.dtype == np.float32 and motion.shape[1] == feature_store.layout.dim
    assert isinstance(motion, np.memmap)


def test_motion_features_decode_to_the_same_global_pose(store):
    _, corpus, feature_store = store
    take = read_split(corpus, "trn")[0]
    data = load_take(take, 16000)
    assert data.motion is not None
    layout = feature_store.layout
    original = data.motion.local_translations()
    # Bone lengths are the corpus mean: the Bandai files differ from each other by < 0.01 cm.
    assert np.abs(np.delete(original - layout.static_translations, layout.translation_joint, axis=1)).max() < 0.01
    with_corpus_bones = np.broadcast_to(layout.static_translations, original.shape).copy()
    with_corpus_bones[:, layout.translation_joint] = original[:, layout.translation_joint]
    expected, _ = forward_kinematics(data.motion.skeleton.parents, with_corpus_bones, data.motion.local_rotations())
    translations, rotations = layout.decode(feature_store.motion(0))
    decoded, _ = forward_kinematics(layout.skeleton.parents, translations, rotations)
    assert np.abs(decoded - expected).max() < 1e-3  # float32 storage


def test_stored_audio_features_equal_streamed_ones(store):
    _, corpus, feature_store = store
    take = read_split(corpus, "trn")[1]
    data = load_take(take, 16000)
    extractor = AudioFeatureExtractor(AudioFeatureConfig())
    rng = np.random.default_rng(5)
    chunks, position = [], 0
    while position < data.audio.size:
        size = int(rng.integers(16, 32000))
        chunks.append(extractor.push(data.audio[position : position + size]))
        position += size
    chunks.append(extractor.finish())
    streamed = np.concatenate(chunks)
    stored = feature_store.audio(1)
    assert stored.shape[0] == 2 * feature_store.motion(1).shape[0]
    rows = min(len(streamed), len(stored))
    assert rows >= len(stored) - 1
    np.testing.assert_array_equal(stored[:rows], streamed[:rows])


def test_words_fill_their_frames_with_their_vectors(store):
    _, _, feature_store = store
    ids = np.asarray(feature_store.word_ids(0))
    vocabulary = feature_store.meta["vocabulary"]
    # "hello" spans 0.20-0.50 s: frames whose centres lie inside, 6..14.
    hello = vocabulary.index("hello")
    assert list(np.flatnonzero(ids == hello)) == list(range(6, 15))
    assert np.all(ids[:6] == -1)
    vectors = WordVectors.load()
    features = feature_store.word_features(ids)
    np.testing.assert_allclose(features[10], vectors.vector("hello"), atol=1e-6)
    assert np.all(features[0] == 0)
    assert {"thank", "you"} <= set(vocabulary)


def test_windows_split_and_normalisation(store):
    _, _, feature_store = store
    takes = feature_store.takes
    assert [t["split"] for t in takes] == ["train", "train", "train", "validation"]
    assert feature_store.windows("validation") and feature_store.windows("train")
    window = feature_store.window(0)
    assert window["motion"].shape[0] == window["words"].shape[0] and window["audio"].shape[0] == 2 * window["motion"].shape[0]
    assert window["words"].shape[1] == 384
    train = np.concatenate(
        [feature_store.normalise_motion(feature_store.motion(i)) for i, t in enumerate(takes) if t["split"] == "train"]
    )
    np.testing.assert_allclose(train.mean(axis=0), 0, atol=1e-3)
    raw = np.asarray(feature_store.motion(0))
    np.testing.assert_allclose(feature_store.denormalise_motion(feature_store.normalise_motion(raw)), raw, atol=1e-3)


def test_ten_second_windows_with_five_second_hop(tmp_path):
    corpus = make_corpus(tmp_path / "c", "genea", long_take_s=23.0)
    feature_store = FeatureStore(build_feature_store(corpus, tmp_path / "s"))
    long_take = [w for w in feature_store.meta["windows"] if w[0] == 0]
    assert long_take == [[0, 0, 300], [0, 150, 300], [0, 300, 300], [0, 450, 240]]


def test_thesis_normalisation_and_hash_split(tmp_path):
    corpus = make_corpus(tmp_path / "c", "bandai", with_val_split=False)
    config = FeatureStoreConfig(normalisation="thesis", validation_fraction=0.5, seed=3)
    feature_store = FeatureStore(build_feature_store(corpus, tmp_path / "s", config))
    splits = [t["split"] for t in feature_store.takes]
    assert set(splits) <= {"train", "validation"} and "train" in splits
    raw = np.asarray(feature_store.motion(0))
    normalised = feature_store.normalise_motion(raw)
    np.testing.assert_array_equal(normalised[:, 3:], raw[:, 3:])  # 6D untouched (eq. 5.9 is for positions)
    assert np.abs(normalised[:, :3]).max() < 50
    np.testing.assert_allclose(feature_store.denormalise_motion(normalised), raw, atol=1e-3)


def test_cached_store_is_reused_and_rebuilt_when_inputs_change(tmp_path, capfd):
    corpus = make_corpus(tmp_path / "c", "bandai")
    assert main(["features", str(corpus), "-o", str(tmp_path / "s")]) == 0
    assert "computing features" in capfd.readouterr().err  # the progress bar
    meta = tmp_path / "s" / "meta.json"
    first = meta.stat().st_mtime_ns
    assert main(["features", str(corpus), "-o", str(tmp_path / "s")]) == 0
    assert meta.stat().st_mtime_ns == first
    tsv = corpus / "trn" / "tsv" / "trn_a.tsv"
    tsv.write_text(tsv.read_text() + "2.5\t2.8\tagain\n")
    os.utime(tsv, ns=(first + 10**9, first + 10**9))
    assert main(["features", str(corpus), "-o", str(tmp_path / "s")]) == 0
    assert "again" in json.loads(meta.read_text())["vocabulary"]
