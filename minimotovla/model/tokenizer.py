"""A small word-level tokenizer, PaliGemma style.

The vocabulary is every word of the task instructions (``minimotovla.sim.TASKS``,
including tasks no demonstration uses, such as "put the red cube in the cup"),
of the stage-0 question and answer templates (``minimotovla.train.stage0``), the
object names, ``yes`` / ``no``, and ``K`` location tokens ``<loc0000>`` ..
``<locK-1>`` shared by both image axes, as PaliGemma's 1024 detection tokens::

    "detect red cube"  ->  "<loc0041><loc0012><loc0047><loc0019> red cube"
                           (y_min, x_min, y_max, x_max bins, then the name)

Sequences are ``<bos> prompt words <sep>`` (the prefix, bidirectional)
followed, in stage 0, by ``answer words <eos>`` (causal). Words the vocabulary
does not know become ``<unk>``, with a warning naming them.
"""
from __future__ import annotations

import re
import warnings
from collections.abc import Iterable

import torch

PAD, BOS, EOS, SEP, UNK = "<pad>", "<bos>", "<eos>", "<sep>", "<unk>"
SPECIALS = (PAD, BOS, EOS, SEP, UNK)  # ids 0..4, in this order
N_LOC_BINS = 64  # K location bins per image axis
_WORD = re.compile(r"<loc\d{4}>|<[a-z]+>|[a-z0-9_]+|[;,.?]")


def split_words(text: str) -> list[str]:
    """Lower-case words, punctuation as its own word, location/special tokens kept whole."""
    return _WORD.findall(text.lower())


def loc_token(b: int) -> str:
    return f"<loc{int(b):04d}>"


class Tokenizer:
    """Word-level tokenizer: ``vocab`` is the list of words, index = id."""

    def __init__(self, vocab: list[str], n_loc: int = N_LOC_BINS):
        if list(vocab[:len(SPECIALS)]) != list(SPECIALS):
            raise ValueError(f"vocab must start with the special tokens {SPECIALS}")
        if len(set(vocab)) != len(vocab):
            raise ValueError("vocab has duplicate words")
        self.vocab, self.n_loc = list(vocab), int(n_loc)
        self.ids = {w: i for i, w in enumerate(self.vocab)}
        self.pad_id, self.bos_id, self.eos_id, self.sep_id, self.unk_id = range(len(SPECIALS))
        self.loc0 = self.ids[loc_token(0)] if n_loc else -1   # loc tokens are contiguous

    @staticmethod
    def build(texts: Iterable[str], n_loc: int = N_LOC_BINS) -> Tokenizer:
        """Vocabulary of every word in ``texts`` (sorted, deterministic) plus loc tokens."""
        words = sorted({w for t in texts for w in split_words(t)} - set(SPECIALS)
                       - {loc_token(b) for b in range(n_loc)})
        return Tokenizer([*SPECIALS, *[loc_token(b) for b in range(n_loc)], *words], n_loc)

    def __len__(self) -> int:
        return len(self.vocab)

    # ------------------------------------------------------------ words <-> ids
    def encode(self, text: str, warn: bool = True) -> list[int]:
        """Word ids of ``text``; unknown words -> ``<unk>`` with a warning naming them."""
        words = split_words(text)
        unknown = [w for w in words if w not in self.ids]
        if unknown and warn:
            warnings.warn(f"unknown words mapped to {UNK}: {sorted(set(unknown))} in {text!r}", stacklevel=2)
        return [self.ids.get(w, self.unk_id) for w in words]

    def decode(self, ids: Iterable[int] | torch.Tensor, skip_special: bool = True) -> str:
        words = [self.vocab[int(i)] for i in ids]
        if skip_special:
            words = [w for w in words if w not in SPECIALS]
        return " ".join(words)

    def loc_id(self, b: int) -> int:
        if not 0 <= b < self.n_loc:
            raise ValueError(f"location bin must be in [0, {self.n_loc}), got {b}")
        return self.loc0 + int(b)

    def is_loc(self, i: int) -> bool:
        return self.loc0 <= int(i) < self.loc0 + self.n_loc

    # ------------------------------------------------------------ batches
    def encode_prefix(self, prompts: list[str], max_len: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """``<bos> prompt <sep>`` for a batch, right-padded: tokens (B, T) long, valid (B, T) bool."""
        seqs = [[self.bos_id, *self.encode(p), self.sep_id] for p in prompts]
        return self._pad(seqs, max_len)[:2]

    def encode_qa(self, prompts: list[str], answers: list[str]) -> tuple[torch.Tensor, ...]:
        """Stage-0 sequences ``<bos> prompt <sep> answer <eos>``, one per row.

        Returns tokens (B, T), ar (B, T) (0 prefix, 1 answer), valid (B, T) and
        targets (B, T): the next token at each position where it is an answer
        token (or ``<eos>``), -100 (ignored by the loss) elsewhere.
        """
        if len(prompts) != len(answers):
            raise ValueError(f"{len(prompts)} prompts but {len(answers)} answers")
        return self.encode_packed([[(p, a)] for p, a in zip(prompts, answers)])[:4]

    def encode_packed(self, rows: list[list[tuple[str, str]]]) -> tuple[torch.Tensor, ...]:
        """Several (prompt, answer) pairs about the same image packed in one row.

        Returns tokens, ar, valid, targets as :meth:`encode_qa`, plus segment
        (B, T) (question k of a row has id k + 1) and text_pos (B, T) (positions
        restart at 0 for each question), for :meth:`model.VLM.forward`.
        """
        seqs, ars, segs, poss = [], [], [], []
        for row in rows:
            seq, ar, seg, pos = [], [], [], []
            for k, (p, a) in enumerate(row):
                pre, ans = [self.bos_id, *self.encode(p), self.sep_id], [*self.encode(a), self.eos_id]
                seq += pre + ans
                ar += [0] * len(pre) + [1] * len(ans)
                seg += [k + 1] * (len(pre) + len(ans))
                pos += list(range(len(pre) + len(ans)))
            seqs.append(seq), ars.append(ar), segs.append(seg), poss.append(pos)
        tokens, valid, ar = self._pad(seqs, None, ars)
        segment, text_pos = self._pad(segs, None)[0], self._pad(poss, None)[0]
        segment[~valid], text_pos[~valid] = 0, 0
        targets = torch.full_like(tokens, -100)
        nxt = torch.where(ar[:, 1:] == 1, tokens[:, 1:], -100)    # predict answer tokens only
        targets[:, :-1] = torch.where(valid[:, 1:], nxt, -100)
        return tokens, ar, valid, targets, segment, text_pos

    def _pad(self, seqs, max_len, ars=None):
        T = max(len(s) for s in seqs) if max_len is None else max_len
        if any(len(s) > T for s in seqs):
            raise ValueError(f"a sequence is longer than max_len={T}")
        tokens = torch.full((len(seqs), T), self.pad_id, dtype=torch.long)
        ar = torch.ones((len(seqs), T), dtype=torch.long)        # padding: ar 1 (and invalid)
        valid = torch.zeros((len(seqs), T), dtype=torch.bool)
        for i, s in enumerate(seqs):
            tokens[i, :len(s)] = torch.tensor(s)
            valid[i, :len(s)] = True
            ar[i, :len(s)] = torch.tensor(ars[i]) if ars else 0
        return tokens, valid, ar

    # ------------------------------------------------------------ files
    def to_dict(self) -> dict:
        return {"vocab": list(self.vocab), "n_loc": self.n_loc}

    @staticmethod
    def from_dict(d: dict) -> Tokenizer:
        return Tokenizer(list(d["vocab"]), int(d["n_loc"]))
