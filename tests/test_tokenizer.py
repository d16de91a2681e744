"""The word-level tokenizer: every task instruction known, unknown words warned, batches right."""
import warnings

import pytest
import torch

from minimotovla.model.tokenizer import SPECIALS, Tokenizer, loc_token, split_words
from minimotovla.sim import TASKS
from minimotovla.train.stage0_data import build_tokenizer


@pytest.fixture(scope="module")
def tok():
    return build_tokenizer()


def test_every_task_instruction_tokenizes_without_unknown_words(tok):
    assert "put the red cube in the cup" in [t.instruction for t in TASKS.values()]
    with warnings.catch_warnings():
        warnings.simplefilter("error")                    # any unknown-word warning fails the test
        for task in TASKS.values():
            ids = tok.encode(task.instruction)
            assert tok.unk_id not in ids
            assert tok.decode(ids) == " ".join(split_words(task.instruction))


def test_unknown_words_map_to_unk_with_a_warning_naming_them(tok):
    with pytest.warns(UserWarning, match=r"\['purple', 'spoon'\]"):
        ids = tok.encode("put the purple spoon in the cup")
    assert ids.count(tok.unk_id) == 2 and len(ids) == 7
    with pytest.warns(UserWarning):
        tokens, valid = tok.encode_prefix(["grab the spoon"])
    assert tokens.shape == valid.shape and int(valid.sum()) == 5


def test_location_tokens_are_contiguous_and_round_trip(tok):
    assert tok.n_loc == 64
    for b in (0, 17, 63):
        assert tok.vocab[tok.loc_id(b)] == loc_token(b) and tok.is_loc(tok.loc_id(b))
    assert split_words("<loc0003><loc0042> red cube") == ["<loc0003>", "<loc0042>", "red", "cube"]
    with pytest.raises(ValueError, match="location bin"):
        tok.loc_id(64)


def test_qa_batches_mark_answers_causal_and_predict_only_them(tok):
    tokens, ar, valid, targets = tok.encode_qa(["is there a cup", "detect red cube"],
                                               ["no", f"{loc_token(1) * 4} red cube"])
    # row 0: <bos> is there a cup <sep> no <eos> + padding
    assert tok.decode(tokens[0], skip_special=False).split()[:8] == \
        ["<bos>", "is", "there", "a", "cup", "<sep>", "no", "<eos>"]
    assert ar[0, :6].tolist() == [0] * 6 and ar[0, 6:8].tolist() == [1, 1]
    assert valid[0].sum() == 8 and valid[1].all()
    assert targets[0].tolist()[:8] == [-100] * 5 + [tok.ids["no"], tok.eos_id, -100]
    assert (targets[0, 8:] == -100).all()                  # nothing predicted on padding
    assert int((targets[1] != -100).sum()) == 7            # 4 locs + 2 words + <eos>


def test_vocabulary_round_trip_and_determinism(tok):
    again = Tokenizer.from_dict(tok.to_dict())
    assert again.vocab == tok.vocab and build_tokenizer().vocab == tok.vocab
    assert tok.vocab[:len(SPECIALS)] == list(SPECIALS)
    with pytest.raises(ValueError, match="special"):
        Tokenizer(["a", "b"])
    assert isinstance(tok.encode_prefix(["push the button"])[0], torch.Tensor)
