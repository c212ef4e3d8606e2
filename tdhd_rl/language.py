"""A word-level tokenizer for language instructions.

A policy's tokenizer is part of the policy: :func:`~tdhd_rl.modules.make_policy` takes it,
training builds it from the demonstrations' instructions and a checkpoint stores its vocabulary,
so the ids a policy embeds are always its own. The instructions themselves belong to the task
suites (:data:`tdhd_rl.envs.tasks.SUITES`); an env publishes the text only.

>>> from tdhd_rl.language import InstructionTokenizer
>>> tok = InstructionTokenizer(["move the left instrument", "lift it"], length=6)
>>> tok.words, tok.encode("lift the left scalpel").tolist()
(['instrument', 'it', 'left', 'lift', 'move', 'the'], [5, 7, 4, 1, 0, 0])
"""
from __future__ import annotations

import re

import numpy as np

__all__ = ["InstructionTokenizer"]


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
