"""Training data: the GENEA 2022 reader, the memory-mapped feature store, training-audio
augmentation and the demo corpus's trigger words. Above the runtime packages: nothing
that serves imports it."""
