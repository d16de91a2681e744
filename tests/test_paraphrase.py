"""Paraphrases and the grounding question (train/paraphrase.py) and stage 0 continued with it.

References: the task table (every task's own instruction is a training phrasing, never a held-out one),
the answer parsed back to the names it was made from, a continued stage 0 at learning rate 0 against
the checkpoint it continued."""
import numpy as np
import pytest
import torch

from minimotovla.model.tokenizer import split_words
from minimotovla.sim import TASKS
from minimotovla.train import paraphrase as pp


def test_every_tasks_instruction_is_a_training_phrasing_and_no_held_out_one():
    for name, task in TASKS.items():
        assert task.instruction in pp.paraphrases(name, "train")
        held = pp.paraphrases(name, "heldout")
        assert held and task.instruction not in held
        assert not set(held) & {t.instruction for t in TASKS.values()}           # no other task's either


def test_the_answer_parses_back_to_the_names_and_questions_are_drawn_from_their_split():
    for obj, target in [("red_cube", "plate"), ("green_cube", "yellow_cube"), ("can", None), ("button", None)]:
        assert pp.parse_ground(pp.ground_answer(obj, target)) == (obj, target)
    assert pp.parse_ground("") == (None, None) and pp.parse_ground("red cube ; moon") == ("red_cube", None)
    rng = np.random.default_rng(0)
    train = pp.ground_questions(rng, 400, "train")
    held = {pp.fill(s, o, t) for k, sp in pp.TEMPLATES.items() for s in sp["heldout"]
            for o in pp.FILLS[k][0] for t in (pp.FILLS[k][1] or (None,))}
    every_train = {pp.fill(s, o, t) for k, sp in pp.TEMPLATES.items() for s in sp["train"]
                   for o in pp.FILLS[k][0] for t in (pp.FILLS[k][1] or (None,))}
    assert not held & every_train                                                # no phrasing in both splits
    for prompt, answer in train:
        assert prompt.startswith("ground ") and prompt[7:] in every_train
        obj, target = pp.parse_ground(answer)
        assert obj is not None and pp.words(obj) in prompt and target != obj
        assert target is None or pp.words(target) in prompt
    assert len({p for p, _ in train}) > 50                                       # many phrasings, not the table's 11


def test_the_vocabulary_holds_every_word_a_template_can_produce():
    from minimotovla.train.stage0_data import build_tokenizer

    tok = build_tokenizer()
    words = {w for t in pp.vocabulary_texts() for w in split_words(t)}
    assert words <= set(tok.vocab)
    assert "topple" in words and "topple" not in {w for t in TASKS.values() for w in split_words(t.instruction)}


@pytest.mark.parametrize("split", ["train", "heldout"])
def test_an_episodes_paraphrase_is_one_of_its_tasks_and_the_same_every_time(split):
    for name in TASKS:
        a = [pp.paraphrase(name, split, s) for s in range(20)]
        assert set(a) <= set(pp.paraphrases(name, split)) and a == [pp.paraphrase(name, split, s) for s in range(20)]


def test_a_continued_stage0_starts_from_the_checkpoint_and_asks_grounding_questions(tmp_path):
    from minimotovla.train.stage0 import train_stage0

    torch.set_num_threads(1)
    first = train_stage0("tiny", root=tmp_path, progress=False, ground=0.5)
    assert first["settings"]["ground"] == 0.5
    g = first["metrics"]["ground"]
    assert g["train_n"] == sum(len(pp.paraphrases(t, "train")) for t in TASKS) and 0 <= g["heldout_exact"] <= 1
    again = train_stage0("tiny", steps=2, lr=0.0, root=tmp_path / "b", progress=False, init=first["path"], ground=0.5)
    assert again["settings"]["init"].endswith("stage0.pt")
    before, after = first["vlm"].state_dict(), again["vlm"].state_dict()
    assert before.keys() == after.keys() and all(torch.equal(before[k], after[k].to(before[k].dtype)) for k in before)
