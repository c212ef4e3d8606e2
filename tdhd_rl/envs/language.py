"""Language instructions of the task suites and a word-level tokenizer over them."""
from __future__ import annotations

import re

import numpy as np

__all__ = ["INSTRUCTIONS", "InstructionTokenizer", "TOKENIZER"]

#: The instruction of every stage, by suite and stage.
INSTRUCTIONS = {
    "needle": {
        "reach": "move the left instrument to the needle midpoint",
        "pick": "grasp the needle with the left instrument and lift it",
        "regrasp": "hand the needle over to the right instrument",
    },
    "tissue": {
        "reach": "move the left instrument to the lesion",
        "lift": "grasp the lesion with the left instrument and lift it",
        "resection": "cut the lesion free with the scissors while holding it up",
    },
}


class InstructionTokenizer:
    """Word-level tokenizer with a fixed vocabulary: 0 pads, 1 is an unknown word."""

    PAD, UNK = 0, 1

    def __init__(self, texts, *, length: int = 16):
        self.words = sorted({w for t in texts for w in self.split(t)})
        self.vocab = {w: i + 2 for i, w in enumerate(self.words)}
        self.length = length

    @staticmethod
    def split(text: str) -> list[str]:
        return re.findall(r"[a-z0-9]+", text.lower())

    @property
    def vocab_size(self) -> int:
        return len(self.vocab) + 2

    def encode(self, text: str, *, strict: bool = False) -> np.ndarray:
        """Word ids padded to ``length``; ``strict`` raises on a word outside the vocabulary."""
        words = self.split(text)
        if strict:
            unknown = [w for w in words if w not in self.vocab]
            if unknown:
                raise ValueError(f"instruction {text!r} has words outside the tokenizer's vocabulary: {unknown}.")
        ids = [self.vocab.get(w, self.UNK) for w in words][: self.length]
        return np.array(ids + [self.PAD] * (self.length - len(ids)), dtype=np.int64)


TOKENIZER = InstructionTokenizer([t for suite in INSTRUCTIONS.values() for t in suite.values()])
