"""Export a trained checkpoint to the two ONNX files the server runs, then check parity:

    python tools/export_onnx.py RUN/checkpoint.pt -o MODEL_DIR --store STORE

The export and the parity check live in training/export.py (they need PyTorch, the
``train`` extra; nothing outside training/ imports torch); its docstring says what the
two files hold. This script is the command a clone runs (``python tools/export_onnx.py``, with the clone
installed by scripts/setup) and an installed package runs as
``python -m gesturestream.tools.export_onnx``.
"""

from __future__ import annotations

from gesturestream.training.export import PARITY_TOLERANCE, export, generator_weights, main, parity, start_pose

__all__ = ["PARITY_TOLERANCE", "export", "generator_weights", "main", "parity", "start_pose"]

if __name__ == "__main__":
    raise SystemExit(main())
