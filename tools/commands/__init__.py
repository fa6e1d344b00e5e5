"""The user-facing commands other than ``client`` and ``bench``: generate, track,
play-bvh, replay, render, evaluate, features, train-face, asr-words (one module each,
``add_arguments`` + ``run``)."""
