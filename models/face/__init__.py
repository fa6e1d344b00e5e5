"""The face: the 61 Live Link Face curve names, the viseme network from speech features
and its per-session stream, procedural blinks, saccades and brows. Imports nothing else
of the project."""
