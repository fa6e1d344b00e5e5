"""Video-driven pose: MediaPipe's landmarks retargeted onto a skeleton and filtered (the
one solver of pose sessions and of ``track``). Imports models.motion only."""
