"""``gesturestream evaluate STORE --model DIR [--checkpoint RUN/best.pt] -o OUT``:
the chapter 5.6 metrics on held-out takes, for the model and for baselines.

Methods: ``model`` (the exported ONNX model, the take's speaker, seed 0, keyframes Slerp-
interpolated as the server does), ``ground_truth`` (reference), ``mean_pose`` (the
training mean, held), ``shifted_gt`` (the take's own capture, circularly shifted by half
its length), ``random_clip`` (another held-out take's capture). Per method: L1 / L2 of
joint positions (cm) and of local rotations (axis-angle, rad) against the capture; FGD
on window features against the training takes; diversity (5.13); multimodality (5.14,
``--seeds`` styles for one audio); beat alignment (5.15); acceleration and jerk; with
``--checkpoint`` (torch) the semantic-discriminator distance and the quality
classifier's "real" probability. Also the model-card checks: motion in silence against
speech, hand motion after trigger words against other words, and a nearest-centroid
classifier telling speakers apart from generated motion.

Prints a table; writes ``OUT/report.json`` and plots (``OUT/*.png``).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from gesturestream.models.dataset.feature_store import FeatureStore
from gesturestream.models.speech.onnx_model import DEFAULT_MODEL_DIR, OnnxGestureModel
from gesturestream.training import metrics
from gesturestream.training.data import GESTURE_WINDOW_S, gesture_onsets, word_onsets
from gesturestream.training.evaluate_report import plot, print_table
from gesturestream.training.take_motion import Motion, from_features, generate, speed_per_frame

__all__ = ["Evaluation", "Motion", "from_features", "generate", "speed_per_frame"]

TRIGGER_KINDS = ("greeting", "farewell", "thanks", "call", "deictic")
Array = NDArray[np.float64]


class Evaluation:
    def __init__(
        self, store: FeatureStore, model: OnnxGestureModel, checkpoint: Path | None, seeds: int, checks: bool = True
    ) -> None:
        from gesturestream.training.data import TrainingData

        self.store, self.model, self.seeds = store, model, seeds
        self.val = TrainingData(store, "validation")
        self.train = TrainingData(store, "train")
        self.fps = self.val.fps
        self.vocabulary: list[str] = list(store.meta["vocabulary"])
        self.checkpoint = checkpoint
        self.with_checks = checks

    def ground_truth(self, take: Any) -> Motion:
        motion = from_features(self.model, self.store.denormalise_motion(take.motion))
        motion.normalised = take.motion
        return motion

    def run(self, progress: bool = True) -> dict[str, Any]:
        model, fps = self.model, self.fps
        takes = self.val.takes
        inputs = [self.val.features(t, 0, t.motion.shape[0]) for t in takes]
        methods, truths = self._methods(inputs, progress)
        reference = np.concatenate(
            [metrics.window_features(m.positions, m.sixd, fps) for m in (self.ground_truth(t) for t in self.train.takes)]
        )
        audio_beats = [metrics.audio_beats(self._log_mel(t), fps * self.val.per) for t in takes]
        discriminators = self._discriminators()
        table: dict[str, dict[str, float]] = {}
        for name, motions in methods.items():
            table[name] = self._row(motions, truths, reference, audio_beats)
            if discriminators is not None:
                table[name] |= discriminators(motions, inputs)
        table["model"]["multimodality_cm"] = self._multimodality(takes, inputs)
        checks = self._checks(takes, inputs, methods["model"], truths) if self.with_checks else {}
        return {
            "methods": table,
            "checks": checks,
            "takes": [t.name for t in takes],
            "model_version": model.version,
            "lookahead_ms": 1000.0 * model.lookahead_frames / model.fps,
            "training_step": model.meta["training"]["step"],
        }

    def _methods(self, inputs: list[Any], progress: bool) -> tuple[dict[str, list[Motion]], list[Motion]]:
        """Each method's motion for every held-out take (the model, the capture, the mean
        pose, the capture shifted by half a take, another take's capture), and the captures."""
        from tqdm import tqdm

        model = self.model
        rng = np.random.default_rng(0)
        mean_features = self.store.denormalise_motion(np.zeros((1, model.motion_dim), np.float32))
        methods: dict[str, list[Motion]] = {k: [] for k in ("model", "ground_truth", "mean_pose", "shifted_gt", "random_clip")}
        takes = self.val.takes
        truths = []
        for take, features in tqdm(list(zip(takes, inputs, strict=True)), desc="generating held-out takes", disable=not progress):
            frames = take.motion.shape[0]
            truth = self.ground_truth(take)
            truths.append(truth)
            methods["ground_truth"].append(truth)
            methods["model"].append(generate(model, features, take.speaker, 0, frames))
            held = np.repeat(mean_features, frames, axis=0)
            methods["mean_pose"].append(from_features(model, held))
            methods["mean_pose"][-1].normalised = np.zeros((frames, model.motion_dim), np.float32)
            shift = frames // 2
            shifted = np.roll(take.motion, shift, axis=0)
            methods["shifted_gt"].append(from_features(model, self.store.denormalise_motion(shifted)))
            methods["shifted_gt"][-1].normalised = shifted
            others = [t for t in takes if t is not take] or [take]
            other = others[int(rng.integers(len(others)))]
            clip = (
                np.resize(other.motion, (frames, other.motion.shape[1]))
                if other.motion.shape[0] < frames
                else other.motion[:frames]
            )
            methods["random_clip"].append(from_features(model, self.store.denormalise_motion(clip)))
            methods["random_clip"][-1].normalised = clip
        return methods, truths

    def _row(self, motions: list[Motion], truths: list[Motion], reference: Array, audio_beats: list[Array]) -> dict[str, float]:
        """One method's figures against the captures (chapter 5.6)."""
        fps = self.fps
        pairs = list(zip(motions, truths, strict=True))
        row: dict[str, float] = {}
        row["l1_position_cm"] = float(np.mean([metrics.l1(m.positions, t.positions) for m, t in pairs]))
        row["l2_position_cm"] = float(np.mean([metrics.l2(m.positions, t.positions) for m, t in pairs]))
        row["l1_rotation_rad"] = float(np.mean([metrics.l1(m.axis_angle, t.axis_angle) for m, t in pairs]))
        row["l2_rotation_rad"] = float(np.mean([metrics.l2(m.axis_angle, t.axis_angle) for m, t in pairs]))
        generated_windows = np.concatenate([metrics.window_features(m.positions, m.sixd, fps) for m in motions])
        row["fgd"] = metrics.frechet_distance(reference, generated_windows)
        row["diversity_cm"] = float(np.mean([metrics.diversity(self._root_relative(m.positions)) for m in motions]))
        motion_beats = [metrics.motion_beats(m.positions, fps) for m in motions]
        alignments = [metrics.beat_alignment(m, b) for m, b in zip(motion_beats, audio_beats, strict=True)]
        row["beat_alignment"] = float(np.mean(alignments))
        row["acceleration_cm_s2"] = float(np.mean([metrics.derivative_magnitude(m.positions, fps, 2) for m in motions]))
        row["jerk_cm_s3"] = float(np.mean([metrics.derivative_magnitude(m.positions, fps, 3) for m in motions]))
        return row

    @staticmethod
    def _root_relative(positions: Array) -> Array:
        return positions - positions[:, :1]

    def _log_mel(self, take: Any) -> Array:
        per = self.val.per
        audio = take.audio.reshape(take.audio.shape[0] * per, -1)
        mean, std = self.store._audio_mean, self.store._audio_std
        raw = audio * std + mean
        return raw[:, : self.model.audio_config.n_mels]

    def _multimodality(self, takes: list[Any], inputs: list[NDArray[np.float32]]) -> float:
        values = []
        for take, features in list(zip(takes, inputs, strict=True))[:4]:
            frames = take.motion.shape[0]
            runs = [
                self._root_relative(generate(self.model, features, take.speaker, seed, frames).positions)
                for seed in range(self.seeds)
            ]
            values.append(metrics.pairwise_l1(runs))
        return float(np.mean(values))

    def _discriminators(self) -> Any:
        if self.checkpoint is None:
            return None
        import torch

        from gesturestream.training.config import ModelConfig
        from gesturestream.training.model import QualityDiscriminator, SemanticDiscriminator, keyframe_audio

        state = torch.load(self.checkpoint, map_location="cpu", weights_only=False)
        config = ModelConfig(**state["model_config"])
        audio_per_keyframe = config.audio_dim * config.audio_frames_per_motion_frame * config.keyframe_interval
        conditional = state.get("train_config", {}).get("conditional_quality", 0)
        quality = QualityDiscriminator(config.motion_dim, audio_dim=audio_per_keyframe if conditional else 0)
        quality.load_state_dict(state["quality"])
        semantic = SemanticDiscriminator(audio_per_keyframe, config.motion_dim)
        semantic.load_state_dict(state["semantic"])
        quality.eval()
        semantic.eval()
        interval = config.keyframe_interval
        window = 60  # keyframes: 10 s, the length both were trained on

        def score(motions: list[Motion], inputs: list[NDArray[np.float32]]) -> dict[str, float]:
            distances, probabilities = [], []
            with torch.no_grad():
                for motion, features in zip(motions, inputs, strict=True):
                    assert motion.normalised is not None
                    normalised = np.asarray(motion.normalised, np.float32)
                    per_frame = len(normalised) > len(features) // interval + 2  # baselines hold every frame
                    keys = normalised[::interval] if per_frame else normalised
                    count = min(len(keys), len(features) // interval)
                    for start in range(0, max(count - window, 0) + 1, window):
                        k = torch.from_numpy(np.ascontiguousarray(keys[start : start + window]))[None]
                        f = torch.from_numpy(np.ascontiguousarray(features[start * interval : (start + k.shape[1]) * interval]))[
                            None
                        ]
                        audio = keyframe_audio(f, config, k.shape[1])
                        distances.append(float(semantic.distance(audio, k)))
                        probabilities.append(float(torch.sigmoid(quality(k, audio))))
            return {"semantic_distance": float(np.mean(distances)), "quality_real_probability": float(np.mean(probabilities))}

        return score

    def _checks(
        self, takes: list[Any], inputs: list[NDArray[np.float32]], generated: list[Motion], truths: list[Motion]
    ) -> dict[str, Any]:
        fps = self.fps
        checks: dict[str, Any] = {}
        # Silence against speech: mean joint speed where no word is spoken for 1 s around.
        for label, motions in (("model", generated), ("ground_truth", truths)):
            silent_speed, speech_speed = [], []
            for take, motion in zip(takes, motions, strict=True):
                has_word = take.word_ids >= 0
                near = np.convolve(has_word.astype(float), np.ones(round(fps)), mode="same") > 0
                speed = speed_per_frame(motion.positions, fps)
                if (~near).any():
                    silent_speed.append(speed[~near].mean())
                if near.any():
                    speech_speed.append(speed[near].mean())
            checks[f"{label}_speed_silence_cm_s"] = float(np.mean(silent_speed)) if silent_speed else None
            checks[f"{label}_speed_speech_cm_s"] = float(np.mean(speech_speed)) if speech_speed else None
        checks["trigger_words"] = self._trigger_classifier(takes, generated, truths)
        checks["speaker_classifier"] = self._speaker_classifier(takes, inputs)
        return checks

    def _word_windows(
        self, takes: list[Any], motions: list[Motion], annotated: list[dict[int, str]] | None
    ) -> list[tuple[int, str, Array]]:
        """(take, trigger kind or 'other', window) for every word onset: root-relative
        joint positions over the 1.5 s after the onset, every third frame.

        Where the store carries the corpus's gesture annotations (``annotated``, from
        ``_annotated_onsets``), a trigger word counts only if the corpus placed its
        gesture (many trigger words get none: a 2 s refractory time, 'I'/'me' sampled,
        overlaps), so the check scores gestures that exist; other trigger words are left
        out of both classes."""
        from gesturestream.models.dataset.gesture_words import TRIGGERS

        length = round(GESTURE_WINDOW_S * self.fps)
        rows = []
        for index, (take, motion) in enumerate(zip(takes, motions, strict=True)):
            ids = take.word_ids
            starts = word_onsets(ids)
            relative = self._root_relative(motion.positions)
            for start in starts:
                if start + length > len(relative):
                    continue
                word = self.vocabulary[int(ids[start])].strip(".,!?;:'\"").lower()
                kind = TRIGGERS.get(word, "other")
                if annotated is not None and kind != "other":
                    kind = annotated[index].get(int(start), "")
                    if not kind:
                        continue  # a trigger word the corpus did not gesture on
                rows.append((index, kind, relative[start : start + length : 3].ravel()))
        return rows

    def _annotated_onsets(self, takes: list[Any]) -> list[dict[int, str]] | None:
        """Per take: word-onset frame -> kind of the lexical gesture placed on that word
        (the trigger word's onset where the annotation gives it; else the last onset
        before the stroke, which lands 0.05 s after it: tools/corpus/build.py), or None
        when the store has no annotations."""
        entries = {t["name"]: t for t in self.store.takes}
        if not takes or any("gestures" not in entries[t.name] for t in takes):
            return None
        return [gesture_onsets(entries[t.name]["gestures"], t.word_ids) for t in takes]

    def _trigger_classifier(self, takes: list[Any], generated: list[Motion], truths: list[Motion]) -> dict[str, Any]:
        """Do trigger-word gestures follow their words? Nearest centroid over the motion
        after each word onset, classes = trigger kinds + 'other', centroids from the
        capture of the *other* held-out takes; accuracy on trigger words for the model's
        motion and for the capture itself, against chance (1 / classes) and against the
        model's motion at shuffled word times."""
        annotated = self._annotated_onsets(takes)
        truth_rows = self._word_windows(takes, truths, annotated)
        model_rows = self._word_windows(takes, generated, annotated)
        kinds = sorted({k for _, k, _ in truth_rows})

        def accuracy(rows: list[tuple[int, str, Array]], shuffle: bool = False) -> float:
            rng = np.random.default_rng(0)
            correct = total = 0
            for held in {i for i, _, _ in rows}:
                train = [(k, w) for i, k, w in truth_rows if i != held]
                if not train:
                    continue
                matrix = np.stack([w for _, w in train])
                mean, std = matrix.mean(axis=0), matrix.std(axis=0) + 1e-6
                centroids = {
                    k: np.mean([(w - mean) / std for t, w in train if t == k], axis=0)
                    for k in kinds
                    if any(t == k for t, _ in train)
                }
                test = [(k, w) for i, k, w in rows if i == held]
                labels = [k for k, _ in test]
                if shuffle:
                    labels = list(rng.permutation(labels))
                for label, (_, window) in zip(labels, test, strict=True):
                    if label == "other":
                        continue
                    scaled = (window - mean) / std
                    guess = min(centroids, key=lambda k: float(np.sum((scaled - centroids[k]) ** 2)))
                    correct += int(guess == label)
                    total += 1
            return correct / max(total, 1)

        return {
            "classes": kinds,
            "chance": 1.0 / max(len(kinds), 1),
            "model_accuracy": accuracy(model_rows),
            "model_accuracy_shuffled_words": accuracy(model_rows, shuffle=True),
            "ground_truth_accuracy": accuracy(truth_rows),
            "trigger_words": sum(1 for _, k, _ in truth_rows if k != "other"),
            "scored": "placed lexical gestures" if annotated is not None else "every trigger word",
        }

    def _speaker_classifier(self, takes: list[Any], inputs: list[NDArray[np.float32]]) -> dict[str, float]:
        """Generate every held-out take as every speaker; nearest-centroid on per-window
        features (mean pose, joint speeds), leave-one-take-out; accuracy against chance."""
        speakers = sorted({int(t["speaker"]) for t in self.store.takes})
        features: dict[int, list[tuple[int, Array]]] = {}
        for index, (take, take_inputs) in enumerate(zip(takes, inputs, strict=True)):
            for speaker in speakers:
                motion = generate(self.model, take_inputs, speaker, 0, take.motion.shape[0])
                windows = metrics.window_features(motion.positions, motion.sixd, self.fps, window_s=4.0, hop_s=2.0)
                features.setdefault(index, []).extend((speaker, w) for w in windows)
        correct = total = 0
        for held in features:
            train_rows = [(s, w) for i, rows in features.items() if i != held for s, w in rows]
            if not train_rows:
                continue
            matrix = np.stack([w for _, w in train_rows])
            mean, std = matrix.mean(axis=0), matrix.std(axis=0) + 1e-6
            centroids = {s: np.mean([(w - mean) / std for t, w in train_rows if t == s], axis=0) for s in speakers}
            for speaker, window in features[held]:
                scaled = (window - mean) / std
                guess = min(centroids, key=lambda s: float(np.sum((scaled - centroids[s]) ** 2)))
                correct += int(guess == speaker)
                total += 1
        return {"accuracy": correct / max(total, 1), "chance": 1.0 / len(speakers), "windows": float(total)}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "store",
        type=Path,
        nargs="?",
        default=None,
        help="feature store with held-out takes (optional with --real-speech)",
    )
    parser.add_argument(
        "--real-speech",
        type=Path,
        default=None,
        metavar="DIR",
        help="also: does the motion follow the voice, on these audio files (word timings from <stem>.tsv beside them)",
    )
    parser.add_argument(
        "--join", action="store_true", help="--real-speech: join the files with their own noise floor (pauses to compare)"
    )
    parser.add_argument("--real-speakers", type=int, default=8, metavar="N", help="--real-speech: speakers 0 .. N-1 (default 8)")
    parser.add_argument(
        "--real-seeds", type=int, default=3, metavar="N", help="--real-speech: seeds 0 .. N-1 per speaker (default 3)"
    )
    parser.add_argument(
        "--reference",
        type=Path,
        action="append",
        default=[],
        metavar="BVH",
        help="--real-speech: also the body statistics of this capture, to compare (repeatable)",
    )
    parser.add_argument(
        "--reference-fps", type=float, default=None, help="--reference: the capture's true frame rate, if its header is wrong"
    )
    parser.add_argument("--model", type=Path, default=DEFAULT_MODEL_DIR, help="exported model directory")
    parser.add_argument(
        "--checkpoint", type=Path, default=None, help="training checkpoint, for the discriminator metrics (torch)"
    )
    parser.add_argument("--seeds", type=int, default=5, help="styles per audio for multimodality")
    parser.add_argument("--no-checks", action="store_true", help="only the metrics table (skips the model-card checks)")
    parser.add_argument("-o", "--out", type=Path, required=True, help="report directory")


def run(args: argparse.Namespace) -> int:
    if args.store is None and args.real_speech is None:
        raise SystemExit("evaluate: give a feature store, --real-speech DIR, or both")
    model = OnnxGestureModel.load(args.model)
    report: dict[str, Any] = {}
    args.out.mkdir(parents=True, exist_ok=True)
    if args.store is not None:
        report = Evaluation(FeatureStore(args.store), model, args.checkpoint, args.seeds, checks=not args.no_checks).run()
        report["table_markdown"] = print_table(report)
        plot(report, args.out)
    if args.real_speech is not None:
        from gesturestream.models.speech.word_vectors import WordVectors
        from gesturestream.training.body_stats import body_table, bvh_body_stats
        from gesturestream.training.voice_coupling import real_speech_check, real_speech_table

        report["real_speech"] = real_speech_check(
            model,
            WordVectors.load(),
            args.real_speech,
            speakers=range(args.real_speakers),
            seeds=range(args.real_seeds),
            join=args.join,
        )
        report["real_speech_table_markdown"] = real_speech_table(report["real_speech"])
        print(report["real_speech_table_markdown"])
        rows = {
            f"model, {label.replace('_', ' ')}": report["real_speech"][label]
            for label in ("audio_only", "with_words")
            if label in report["real_speech"]
        }
        for path in args.reference:
            rows[f"reference {path.name}"] = report.setdefault("references", {})[path.name] = bvh_body_stats(
                path, fps=args.reference_fps
            )
        report["body_table_markdown"] = body_table(rows)
        print(report["body_table_markdown"])
    (args.out / "report.json").write_text(json.dumps(report, indent=2) + "\n")
    return 0
