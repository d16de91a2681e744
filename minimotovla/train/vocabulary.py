"""Instruction words the stage-0 backbone was trained without.

The tokenizer's vocabulary holds every word of the task instructions (``model/tokenizer.py``),
and a stage-0 checkpoint carries the vocabulary it was trained with. A task added after the
backbone was trained can bring words it lacks ("slide", "twice", "wipe"), which the backbone
cannot encode. Retraining stage 0 for them is not needed, because stage 0 never reads an
instruction: its inputs are the question templates (``detect red cube``, ``is there a cup``,
``list objects``), and the words that only instructions use ("put", "stack", "knock", "push",
"over", "on", "in", "the") were shaped in stage 0 by one thing only, the tied output head,
which pushed their logits down as words that are never the answer. Their embedding rows
are the reference for a new word:

    e_new = mean(e_w for w in instruction-only words) + deviation

with the deviation drawn, per dimension, from a normal distribution of those rows' spread
about their mean (seeded by the word itself: the same row on every machine, whatever order
words are added in). A new word is then a word like "knock" was when stages 1 and 2
started: an input token the VLM has never read, distinct from every other word and never a
likely answer. Stages 1 and 2 learn what it means (the VLM is frozen in both by default, so
the Predictor learns to read the KV cache the word leaves).

``load_stage0`` (``train/checkpoint.py``) extends a backbone this way when it lacks words of
the project's vocabulary, and the checkpoints of stages 1 and 2 keep the extended vocabulary.
"""
from __future__ import annotations

import hashlib
from dataclasses import replace

import torch

from ..model.tokenizer import SPECIALS, Tokenizer, loc_token, split_words

EMBED = "embed.weight"  # the VLM's token embedding (also its tied output head)


def instruction_only_words(tok: Tokenizer) -> list[str]:
    """Words of ``tok`` that no stage-0 question or answer uses: the instructions' own words."""
    from .stage0_data import template_texts

    read = {w for t in template_texts() for w in split_words(t)}
    locs = {loc_token(b) for b in range(tok.n_loc)}
    return [w for w in tok.vocab if w not in read and w not in locs and w not in SPECIALS]


def missing_words(tok: Tokenizer) -> list[str]:
    """Words of the project's vocabulary (``stage0_data.build_tokenizer``) that ``tok`` lacks, in its order."""
    from .stage0_data import build_tokenizer

    return [w for w in build_tokenizer(tok.n_loc).vocab if w not in tok.ids]


def new_rows(embed: torch.Tensor, tok: Tokenizer, words: list[str]) -> torch.Tensor:
    """(len(words), D) embedding rows for ``words`` (module docstring): the instruction-only
    words' mean plus a deviation of their spread, seeded by each word."""
    ref = [tok.ids[w] for w in instruction_only_words(tok)]
    if len(ref) < 2:
        raise ValueError("the backbone's vocabulary has fewer than two instruction-only words to start new ones from")
    rows = embed[ref].float()                                        # (R, D)
    mean, spread = rows.mean(0), rows.std(0)                         # (D,), (D,)
    out = []
    for w in words:
        g = torch.Generator().manual_seed(int(hashlib.sha256(w.encode()).hexdigest()[:15], 16))
        out.append(mean + spread * torch.randn(mean.shape, generator=g))
    return torch.stack(out).to(embed.dtype) if out else embed.new_zeros(0, embed.shape[1])


def extend_vocabulary(weights: dict, tok: Tokenizer, cfg):
    """(weights, tokenizer, config) of a stage-0 VLM with the project's missing words appended
    (unchanged if none is missing). ``weights`` is the VLM's state dict; ``cfg`` a ModelConfig."""
    words = missing_words(tok)
    if not words:
        return weights, tok, cfg
    embed = weights[EMBED]
    weights = dict(weights)
    weights[EMBED] = torch.cat([embed, new_rows(embed, tok, words)], 0)   # (V + new, D)
    tok = Tokenizer(tok.vocab + words, tok.n_loc)
    cfg = replace(cfg, vlm=replace(cfg.vlm, vocab_size=len(tok)))
    return weights, tok, cfg
