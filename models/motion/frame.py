"""The one frame type every source makes and every output reads.

A ``MotionFrame`` is a pose at a moment of a session: per-joint local transforms in the
skeleton's authored units (translations, quaternions xyzw), stamped with its sequence
number and session time; sources that have named curves (face blendshapes, ARKit's 52
names) add their values, in the order the session's ``ready`` announced.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True)
class MotionFrame:
    seq: int
    time_s: float  # session time this pose belongs to
    translations: NDArray[np.float64]  # (J, 3) local
    rotations: NDArray[np.float64]  # (J, 4) local, xyzw
    curves: NDArray[np.float64] | None = None  # (C,) in the announced curve order; None: no curves
