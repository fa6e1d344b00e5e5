"""The demo corpus's trigger words and the gesture kind each asks for. The corpus
builder places lexical gestures by them (tools/corpus/); the evaluation's trigger-word
check scores a model against them (training/evaluate.py)."""

from __future__ import annotations

TRIGGERS: dict[str, str] = {
    **dict.fromkeys(["hello", "hi", "hey", "welcome", "morning", "greetings"], "greeting"),
    **dict.fromkeys(["bye", "goodbye", "farewell", "later", "goodnight"], "farewell"),
    **dict.fromkeys(["this", "there", "here", "that", "look", "way"], "deictic"),
    **dict.fromkeys(["thanks", "thank", "grateful", "appreciate", "sorry"], "thanks"),
    **dict.fromkeys(["i", "me", "my", "myself"], "self"),
    **dict.fromkeys(["come", "excuse", "listen", "attention"], "call"),
    **dict.fromkeys(["yes", "okay", "sure", "right", "exactly", "agree"], "respond"),
}
