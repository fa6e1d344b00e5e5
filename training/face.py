"""Training the face's viseme network (models/face/model.py) on ``tools/corpus/face_speech.py``'s
labelled feature rows: a two-hidden-layer perceptron over each frame's window of rows,
cross-entropy with rarer visemes weighted up, a random spectral tilt per window (a
microphone's colour), a held-out tenth of the utterances; writes ``face_model.npz``
(copy it and ``face_model.json`` into ``models/face_model/``). PyTorch: the train extra.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from gesturestream.models.face.inputs import INPUT_DIM, N_MELS, silence_input_row, subtract_spectral_mean
from gesturestream.models.face.model import CONTEXT_AFTER_ROWS, CONTEXT_BEFORE_ROWS, ROWS_PER_FRAME, VISEMES, WINDOW_ROWS
from gesturestream.models.face.procedural import SPEECH_BELOW_PEAK


def windows_index(utterance_frames: NDArray[np.int64]) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """For every frame, the row index its window starts at (into the rows padded per
    utterance with silence rows either side) and its utterance number."""
    starts, owners = [], []
    padded_start = 0
    for number, frames in enumerate(utterance_frames.tolist()):
        # Each utterance is laid out as CONTEXT_BEFORE silence rows, its rows, CONTEXT_AFTER silence rows.
        starts.append(padded_start + np.arange(frames) * ROWS_PER_FRAME)
        owners.append(np.full(frames, number))
        padded_start += CONTEXT_BEFORE_ROWS + frames * ROWS_PER_FRAME + CONTEXT_AFTER_ROWS
    return np.concatenate(starts), np.concatenate(owners)


def padded_rows(rows: NDArray[np.float32], utterance_frames: NDArray[np.int64]) -> NDArray[np.float32]:
    silence = silence_input_row()
    parts, at = [], 0
    for frames in utterance_frames.tolist():
        count = frames * ROWS_PER_FRAME
        parts += [np.repeat(silence, CONTEXT_BEFORE_ROWS, 0), rows[at : at + count], np.repeat(silence, CONTEXT_AFTER_ROWS, 0)]
        at += count
    return np.concatenate(parts)


def train(
    data: dict[str, Any],
    out: Path,
    epochs: int,
    hidden: tuple[int, int],
    seed: int,
    threads: int,
    class_weight_power: float = 0.5,
    spectral_mean: bool = False,
) -> dict[str, Any]:
    import torch

    torch.manual_seed(seed)
    torch.set_num_threads(threads)
    raw_rows, spectral_mean_start = _from_spectral_mean(data["rows"], data["utterance_frames"], spectral_mean)
    windows = _FaceWindows(raw_rows, data["utterance_frames"], int(data["copies"]))
    labels = torch.from_numpy(data["labels"])
    counts = np.bincount(data["labels"][~windows.held_out], minlength=len(VISEMES)).astype(np.float64)
    # Rare classes count more (p/b/m closures are short and few), softened by a power below 1.
    weights = torch.tensor((counts.sum() / np.maximum(counts, 1) / len(VISEMES)) ** class_weight_power, dtype=torch.float32)
    net = torch.nn.Sequential(
        torch.nn.Linear(WINDOW_ROWS * INPUT_DIM, hidden[0]),
        torch.nn.ReLU(),
        torch.nn.Dropout(0.2),
        torch.nn.Linear(hidden[0], hidden[1]),
        torch.nn.ReLU(),
        torch.nn.Linear(hidden[1], len(VISEMES)),
    )
    optimiser = torch.optim.AdamW(net.parameters(), lr=1e-3, weight_decay=1e-4)
    train_index, test_index = windows.train_index, windows.test_index
    steps_per_epoch = -(-len(train_index) // 512)
    schedule = torch.optim.lr_scheduler.OneCycleLR(optimiser, max_lr=2e-3, total_steps=epochs * steps_per_epoch)
    loss_fn = torch.nn.CrossEntropyLoss(weight=weights, label_smoothing=0.05)
    history = []
    for epoch in range(epochs):
        net.train()
        order = train_index[torch.randperm(len(train_index))]
        total = 0.0
        for first in range(0, len(order), 512):
            index = order[first : first + 512]
            inputs = windows.tilted(windows.batch(index))
            inputs = inputs + 0.05 * torch.randn_like(inputs)
            loss = loss_fn(net(inputs), labels[index])
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
            schedule.step()
            total += float(loss) * len(index)
        accuracy, per_class = _accuracy(net, windows.batch, test_index, labels)
        history.append({"epoch": epoch + 1, "loss": total / len(order), "held_out_accuracy": accuracy})
        print(f"epoch {epoch + 1}/{epochs}: loss {total / len(order):.3f}, held-out accuracy {accuracy:.3f}", file=sys.stderr)
    _save(net, windows, spectral_mean_start, out)
    return {"history": history, "held_out_per_class_recall": per_class, "train_frames": len(train_index)}


def _from_spectral_mean(
    raw_rows: NDArray[np.float32], frames: NDArray[np.int64], spectral_mean: bool
) -> tuple[NDArray[np.float32], NDArray[np.float32] | None]:
    """Each utterance's rows from the training speech's mean spectrum, as a session
    starts (``spectral_mean``), and that starting mean; else the rows as they are."""
    if not spectral_mean:
        return raw_rows, None
    speech = raw_rows[:, N_MELS] > SPEECH_BELOW_PEAK
    start = raw_rows[speech, :N_MELS].mean(axis=0).astype(np.float32)
    parts, at = [], 0
    for count in (frames * ROWS_PER_FRAME).tolist():
        parts.append(subtract_spectral_mean(raw_rows[at : at + count], start)[0])
        at += count
    return np.concatenate(parts), start


class _FaceWindows:
    """The training rows padded per utterance and normalised, each frame's window of
    rows by index, a held-out tenth of the utterances (every copy of one)."""

    def __init__(self, raw_rows: NDArray[np.float32], frames: NDArray[np.int64], copies: int) -> None:
        import torch

        rows = padded_rows(raw_rows, frames)
        self.mean = rows.mean(axis=0)
        self.std = rows.std(axis=0) + 1e-3
        self.normalised = torch.from_numpy(((rows - self.mean) / self.std).astype(np.float32))
        starts, owners = windows_index(frames)
        self.held_out = (owners // copies) % 10 == 0
        self.train_index = torch.from_numpy(np.flatnonzero(~self.held_out))
        self.test_index = torch.from_numpy(np.flatnonzero(self.held_out))
        self.offsets = torch.arange(WINDOW_ROWS)
        self.starts = torch.from_numpy(starts)
        # A microphone's and room's colour: a random spectral tilt (up to about +-6 dB across
        # the band) on each training window's mel rows, in normalised units.
        self.ramp = torch.from_numpy((np.linspace(-1.0, 1.0, N_MELS) / self.std[:N_MELS]).astype(np.float32))

    def batch(self, index: Any) -> Any:
        return self.normalised[self.starts[index][:, None] + self.offsets[None, :]].reshape(len(index), -1)

    def tilted(self, inputs: Any) -> Any:
        import torch

        windows = inputs.reshape(len(inputs), WINDOW_ROWS, INPUT_DIM).clone()
        tilt = 0.35 * torch.randn(len(inputs), 1, 1)
        windows[:, :, :N_MELS] += tilt * self.ramp
        return windows.reshape(len(inputs), -1)


def _save(net: Any, windows: _FaceWindows, spectral_mean_start: NDArray[np.float32] | None, out: Path) -> None:
    """``face_model.npz``: the normalisation, each layer's weights (inputs x outputs) and bias."""
    import torch

    layers = [module for module in net if isinstance(module, torch.nn.Linear)]
    arrays: dict[str, Any] = {
        "mean": windows.mean.astype(np.float32),
        "std": windows.std.astype(np.float32),
        "layer_count": np.array(len(layers)),
    }
    if spectral_mean_start is not None:
        arrays["spectral_mean_start"] = spectral_mean_start
    for number, layer in enumerate(layers):
        arrays[f"w{number}"] = layer.weight.detach().numpy().T.astype(np.float32)
        arrays[f"b{number}"] = layer.bias.detach().numpy().astype(np.float32)
    out.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(out / "face_model.npz", **arrays)


def _accuracy(net: Any, batch: Any, index: Any, labels: Any) -> tuple[float, dict[str, float]]:
    import torch

    net.eval()
    with torch.no_grad():
        predicted = torch.cat([net(batch(index[first : first + 4096])).argmax(1) for first in range(0, len(index), 4096)])
    truth = labels[index]
    recall = {
        name: float((predicted[truth == number] == number).float().mean()) if bool((truth == number).any()) else float("nan")
        for number, name in enumerate(VISEMES)
    }
    return float((predicted == truth).float().mean()), recall
