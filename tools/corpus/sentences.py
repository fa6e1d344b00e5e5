"""Sentences to speak: natural English from the ChatterBot corpus (PyPI
``chatterbot-corpus``, BSD-3-Clause, conversational lines on many topics) and sentences
built around the trigger words that carry lexical gestures."""

from __future__ import annotations

import random
import re
from pathlib import Path

ALLOWED = re.compile(r"[A-Za-z0-9 ,.'!?;:\-]+")

_TEMPLATES = {
    "greeting": [
        "Hello, it is good to see you {when}.",
        "Hi there, how has your {thing} been?",
        "Hey, welcome to the {place}.",
        "Good morning, I hope the {thing} went well.",
        "Hello everyone, thanks for joining {when}.",
    ],
    "farewell": [
        "Well, goodbye for now, see you {when}.",
        "Bye, and enjoy the rest of your {thing}.",
        "I have to go now, goodbye.",
        "Talk to you later, have a good {thing}.",
        "Goodnight, and take care on the way {dir}.",
    ],
    "deictic": [
        "Look over there, by the {place}.",
        "This is the {thing} I was telling you about.",
        "The {place} is right here.",
        "Go that way and turn {dir} at the {place}.",
        "Put it here, next to the {thing}.",
    ],
    "thanks": [
        "Thank you so much for the {thing}.",
        "Thanks, I really appreciate your help {when}.",
        "I am sorry about the {thing}.",
        "I am grateful for everything you did {when}.",
        "Thank you, that was very kind.",
    ],
    "self": [
        "I think I can help you with the {thing}.",
        "Let me tell you what I saw at the {place}.",
        "My favourite {thing} is this one.",
        "Do you want me to come {when}?",
        "I was at the {place} myself {when}.",
    ],
    "call": [
        "Excuse me, could you come over to the {place}?",
        "Listen, I have news about the {thing}.",
        "Come here for a moment, please.",
        "May I have your attention, the {thing} is ready.",
        "Hey, come and see the {thing}.",
    ],
    "respond": [
        "Yes, that is exactly right.",
        "Okay, I agree with you about the {thing}.",
        "Sure, we can meet at the {place} {when}.",
        "Right, the {thing} is ready.",
        "Yes, I agree, let us do it {when}.",
    ],
}
_FILL = {
    "when": ["today", "tomorrow", "tonight", "this week", "again soon", "next time", "this morning", "later on"],
    "thing": [
        "weekend",
        "trip",
        "project",
        "meeting",
        "book",
        "dinner",
        "holiday",
        "garden",
        "new car",
        "concert",
        "lesson",
        "game",
    ],
    "place": ["station", "library", "office", "museum", "park", "kitchen", "front door", "market", "old bridge", "school"],
    "dir": ["left", "right", "home", "back", "north", "down"],
}


def corpus_sentences() -> list[str]:
    import chatterbot_corpus
    import yaml

    root = Path(chatterbot_corpus.__file__).parent / "data" / "english"
    found: set[str] = set()
    for path in sorted(root.glob("*.yml")):
        data = yaml.safe_load(path.read_text(encoding="utf-8")) or {}
        for conversation in data.get("conversations", []):
            for line in conversation:
                if not isinstance(line, str):
                    continue
                for sentence in re.split(r"(?<=[.!?])\s+", line.strip()):
                    sentence = sentence.strip()
                    if 3 <= len(sentence.split()) <= 22 and ALLOWED.fullmatch(sentence) and not re.search(r"\d", sentence):
                        found.add(sentence[0].upper() + sentence[1:])
    return sorted(found)


def trigger_sentences(rng: random.Random, count: int) -> list[str]:
    kinds = sorted(_TEMPLATES)
    out: set[str] = set()
    attempts = 0
    while len(out) < count and attempts < 50 * count:
        attempts += 1
        template = rng.choice(_TEMPLATES[kinds[attempts % len(kinds)]])
        out.add(re.sub(r"\{(\w+)\}", lambda m: rng.choice(_FILL[m.group(1)]), template))
    return sorted(out)


def sentence_pool(seed: int, trigger_count: int = 800) -> list[str]:
    rng = random.Random(seed)
    pool = corpus_sentences() + trigger_sentences(rng, trigger_count)
    rng.shuffle(pool)
    return pool
