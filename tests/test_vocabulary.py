"""Words of tasks added after the backbone: appended like the words stage 0 never read.

Reference: the shipped backbone itself (its own rows are untouched; a new row has the
instruction-only words' statistics) and a second computation of the same rows in another order.
"""
import torch

from minimotovla.model.tokenizer import Tokenizer, split_words
from minimotovla.sim import TASKS
from minimotovla.train.checkpoint import load_checkpoint, load_stage0, shipped_stage0_path
from minimotovla.train.vocabulary import EMBED, instruction_only_words, missing_words, new_rows


def _shipped():
    path = shipped_stage0_path("classroom")
    ckpt = load_checkpoint(path)
    return path, ckpt, Tokenizer.from_dict(ckpt["tokenizer"])


def test_every_instruction_word_is_encodable_after_loading():
    path, ckpt, old = _shipped()
    vlm, tok, cfg, _ = load_stage0(path, "classroom")
    words = {w for t in TASKS.values() for w in split_words(t.instruction)}
    assert words <= set(tok.ids) and cfg.vlm.vocab_size == len(tok) == vlm.embed.weight.shape[0]
    assert tok.vocab[:len(old)] == old.vocab, "the backbone's own ids are kept"
    torch.testing.assert_close(vlm.embed.weight[:len(old)].detach(), ckpt["model"][EMBED])
    assert not missing_words(tok)


def test_new_rows_look_like_the_instruction_only_rows_and_do_not_depend_on_order():
    _, ckpt, old = _shipped()
    embed = ckpt["model"][EMBED]
    new = missing_words(old)
    assert new, "the shipped backbone predates some task words"
    rows = new_rows(embed, old, new)
    again = new_rows(embed, old, new[::-1]).flip(0)
    torch.testing.assert_close(rows, again)
    ref = embed[[old.ids[w] for w in instruction_only_words(old)]]
    assert torch.isfinite(rows).all()
    # the same norm as the words stage 0 never read as input (within 10 %), far from the words it did
    assert abs(rows.norm(dim=1).mean() / ref.norm(dim=1).mean() - 1) < 0.1
    assert abs(rows.mean(0) - ref.mean(0)).max() < 4 * ref.std(0).max()
    assert len({tuple(r.tolist()) for r in rows}) == len(new), "every word its own row"
