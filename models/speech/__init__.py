"""The speech runtime: streaming audio features, ASR word timelines and word vectors,
the exported model on onnxruntime, the per-session streaming pipeline with its declared
phases, voice pacing, and the batch runner that drives many sessions' model work.
Imports models.motion and models.face only."""
