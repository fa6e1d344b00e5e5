"""``gesturestream build-corpus`` (build.py): the demo corpus, speech synthesis with word
timings, sentences, co-speech motion composed from real capture; and the face's
training speech with phone timings (face_speech.py)."""
