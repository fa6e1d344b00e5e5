"""Export a trained checkpoint to the two ONNX files the server runs, then check parity:

    python tools/export_onnx.py RUN/checkpoint.pt -o MODEL_DIR --store STORE

The export and the parity check live in training/export.py (they need PyTorch, the
``train`` extra; nothing outside training/ imports torch); its docstring says what the
two files hold. This script is the command a clone or an installed package runs.
"""

from __future__ import annotations

import sys
from pathlib import Path

if __name__ == "__main__" and not __package__:  # python tools/export_onnx.py, from a clone
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from training.export import PARITY_TOLERANCE, export, generator_weights, main, parity, start_pose

__all__ = ["PARITY_TOLERANCE", "export", "generator_weights", "main", "parity", "start_pose"]

if __name__ == "__main__":
    raise SystemExit(main())
