"""Training for real voices: channel-augmented audio copies in the feature store and
word dropout in the training batches (issue 12's levers), on real parts."""

import numpy as np
import pytest

from gesturestream.models.dataset.audio_augment import augment_speech, augmentation_seed
from gesturestream.models.dataset.feature_store import FeatureStore, FeatureStoreConfig, build_feature_store
from tests.corpus_helpers import make_corpus, speechlike

pytestmark = [pytest.mark.slow, pytest.mark.training]  # builds an augmented feature store

RATE = 16000


def test_augmented_speech_is_reproducible_bounded_in_time_and_never_digitally_silent():
    pytest.importorskip("audiomentations")
    clean = np.concatenate([np.zeros(RATE), speechlike(3.0, RATE, 1), np.zeros(RATE)]).astype(np.float32)
    one, again = augment_speech(clean, RATE, 7), augment_speech(clean, RATE, 7)
    assert np.array_equal(one, again) and one.shape == clean.shape and one.dtype == np.float32
    assert not np.array_equal(one, augment_speech(clean, RATE, 8))
    assert np.abs(one).max() <= 1.0
    for seed in range(6):
        augmented = augment_speech(clean, RATE, seed)
        assert np.sqrt(np.mean(augmented[: RATE // 2] ** 2)) > 1e-4  # a noise floor where the take had zeros
        # nothing moves in time: the speech still starts where it did (energy envelope)
        envelope = np.sqrt(np.convolve(augmented**2, np.ones(400) / 400, "same"))
        onset = np.flatnonzero(envelope > 0.2 * envelope.max())[0] / RATE
        assert 0.95 < onset < 1.2, (seed, onset)
    assert augmentation_seed(0, "take", 1) == augmentation_seed(0, "take", 1) != augmentation_seed(0, "take", 2)


def test_the_store_holds_augmented_copies_of_training_takes_only(tmp_path):
    pytest.importorskip("audiomentations")
    corpus = make_corpus(tmp_path / "corpus", "bandai")
    plain = FeatureStore(build_feature_store(corpus, tmp_path / "plain"))
    store = FeatureStore(build_feature_store(corpus, tmp_path / "augmented", FeatureStoreConfig(augment_copies=2)))
    train = [t for t in plain.takes if t["split"] == "train"]
    names = [t["name"] for t in store.takes]
    assert len(store.takes) == len(plain.takes) + 2 * len(train)
    assert [t for t in store.takes if t["split"] == "validation"] == [t for t in plain.takes if t["split"] == "validation"]
    assert len(store.windows("train")) == 3 * len(plain.windows("train"))
    for take in train:
        original = names.index(take["name"])
        copy = names.index(f"{take['name']}.aug1")
        assert store.takes[copy]["augmented_from"] == take["name"]
        np.testing.assert_array_equal(store.motion(copy), store.motion(original))
        np.testing.assert_array_equal(store.word_ids(copy), store.word_ids(original))
        assert store.audio(copy).shape == store.audio(original).shape
        assert not np.array_equal(store.audio(copy), store.audio(original))


def test_word_dropout_removes_a_crops_words_and_its_gesture_labels(tiny_model):
    pytest.importorskip("torch")
    from gesturestream.training.data import IGNORED_KIND, TrainingData

    data = TrainingData(FeatureStore(tiny_model["store"]), "train")
    audio_width = data.takes[0].audio.shape[1]
    kept = data.sample(np.random.default_rng(3), 8, 90)
    assert np.abs(kept["features"][:, :, audio_width:]).sum() > 0  # the corpus has words
    dropped = data.sample(np.random.default_rng(3), 8, 90, word_dropout=1.0)
    assert np.all(dropped["features"][:, :, audio_width:] == 0)
    np.testing.assert_array_equal(dropped["features"][:, :, :audio_width], kept["features"][:, :, :audio_width])
    assert np.all(dropped["gesture_kind"] == IGNORED_KIND)
    np.testing.assert_array_equal(dropped["motion"], kept["motion"])
