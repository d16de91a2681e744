"""Other words for the same task: paraphrases of the instructions, and the grounding question.

The simulator's task table gives each task one instruction. A policy that finds its object by looking
that exact string up in the table (``grounding.task_of``) has a perfect parser: it refuses "press the
button" and hands every task its object for free. Here the words themselves must say what to look at:
stage 0 also learns the question ``ground <instruction>``, answered with the object's words and, for a
task that has one, `` ; `` and the target's::

    ground put the red cube on the plate      ->  red cube ; plate
    ground knock over the can                 ->  can

Its instructions come from templates per task kind (:data:`TEMPLATES`), filled with *any* fitting
object, not only the task table's pairs, so that what is learned is to read the noun phrases, not to
recall eleven strings. Two sets of templates: ``train`` (the table's own phrasing among them) for
stage 0, and ``heldout``, never trained on, with words of their own ("tip", "topple", "shove"): the
policy's success with them beside the exact instructions is the test (``evaluate --instructions
heldout``). A word that occurs only in held-out templates is still in the vocabulary (its embedding row
made as any new word's, ``train/vocabulary.py``), so it reaches the model as an unread word, not as
unknown.
"""
from __future__ import annotations

import numpy as np

SPLITS = ("train", "heldout")
CUBES = ("red_cube", "green_cube", "blue_cube", "yellow_cube")
TARGETS = ("plate", "basket", "towel", "cup")
IN = {"basket", "cup"}   # targets an object goes *in* (the others: *on*)

# kind -> split -> templates; {o}: the object's words, {t}: the target's, {r}: "on" or "in"
TEMPLATES = {
    "pick_place": {"train": ("put the {o} {r} the {t}", "place the {o} {r} the {t}", "move the {o} to the {t}",
                             "pick up the {o} and put it {r} the {t}"),
                   "heldout": ("set the {o} down {r} the {t}", "bring the {o} to the {t}", "drop the {o} {r} the {t}")},
    "stack": {"train": ("stack the {o} on the {t}", "put the {o} on top of the {t}", "place the {o} on the {t}"),
              "heldout": ("set the {o} on top of the {t}", "pile the {o} onto the {t}")},
    "knock_over": {"train": ("knock over the {o}", "knock the {o} over", "push the {o} over"),
                   "heldout": ("tip over the {o}", "topple the {o}")},
    "push_button": {"train": ("push the {o}", "push down the {o}"),
                    "heldout": ("press the {o}", "hit the {o}")},
    "slide": {"train": ("slide the {o} away", "push the {o} away"),
              "heldout": ("slide the {o} forward", "shove the {o} away")},
    "press_twice": {"train": ("press the {o} twice", "push the {o} two times"),
                    "heldout": ("press the {o} two times", "tap the {o} twice")},
    "turn": {"train": ("turn the {o}", "rotate the {o}"),
             "heldout": ("twist the {o}", "turn the {o} a little")},
    "wipe": {"train": ("wipe the {o}", "rub the {o}"),
             "heldout": ("clean the {o}", "wipe over the {o}")},
}
# kind -> (objects it may name, targets it may name or () for none): what the grounding questions fill in
FILLS = {"pick_place": (CUBES, TARGETS), "stack": (CUBES, CUBES), "knock_over": (("can",), ()),
         "push_button": (("button",), ()), "slide": (CUBES, ()), "press_twice": (("button",), ()),
         "turn": (CUBES, ()), "wipe": (("towel",), ())}


def words(name: str) -> str:
    """``red_cube`` -> ``red cube``: an object's words, as every question and answer says them."""
    return name.replace("_", " ")


def fill(template: str, obj: str, target: str | None) -> str:
    """One instruction: ``template`` with the object's (and target's) words."""
    rel = "in" if target in IN else "on"
    return template.format(o=words(obj), t=words(target or ""), r=rel)


def ground_answer(obj: str, target: str | None) -> str:
    """What ``ground <instruction>`` answers: the object's words, then `` ; `` and the target's, if any."""
    return words(obj) + (f" ; {words(target)}" if target else "")


def paraphrases(task: str, split: str = "heldout") -> list[str]:
    """Every instruction of ``task`` (a task table name) in ``split``'s templates, its own objects."""
    from ..sim import TASKS

    t = TASKS[task]
    return [fill(s, t.obj, t.target) for s in TEMPLATES[t.kind][split]]


def paraphrase(task: str, split: str, seed: int) -> str:
    """One instruction of ``task`` from ``split``, drawn with ``seed`` (an episode's: the same on every run)."""
    options = paraphrases(task, split)
    return options[int(np.random.default_rng([int(seed), 11]).integers(len(options)))]


def ground_questions(rng: np.random.Generator, n: int, split: str = "train") -> list[tuple[str, str]]:
    """``n`` (prompt, answer) grounding questions: a kind, a template of ``split`` and fitting objects drawn."""
    kinds, out = sorted(TEMPLATES), []
    for _ in range(n):
        kind = kinds[int(rng.integers(len(kinds)))]
        objs, targets = FILLS[kind]
        obj = objs[int(rng.integers(len(objs)))]
        others = [t for t in targets if t != obj]
        target = others[int(rng.integers(len(others)))] if others else None
        temps = TEMPLATES[kind][split]
        out.append((f"ground {fill(temps[int(rng.integers(len(temps)))], obj, target)}", ground_answer(obj, target)))
    return out


def parse_ground(answer: str) -> tuple[str | None, str | None]:
    """(object, target) body names of a ``ground`` answer; None where a part names no object of the world."""
    from ..sim.scene import OBJECTS

    by_words = {words(n): n for n in OBJECTS}
    parts = [p.strip() for p in answer.split(";")]
    obj = by_words.get(parts[0]) if parts and parts[0] else None
    target = by_words.get(parts[1]) if len(parts) > 1 else None
    return obj, target


def vocabulary_texts() -> list[str]:
    """Every text the templates can produce (for the tokenizer: ``stage0_data.default_texts``)."""
    texts = ["ground ;"]
    for kind, splits in TEMPLATES.items():
        objs, targets = FILLS[kind]
        for temps in splits.values():
            texts += [fill(s, o, t) for s in temps for o in objs for t in (targets or (None,)) if t != o]
    return texts
