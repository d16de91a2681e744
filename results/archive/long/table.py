"""Print the tables of README.md in this folder from its JSON files: python results/long/table.py"""
import json
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROWS = [  # (file stem, row name)
    ("pi0_3000", "pi0 (B), 3000 steps"),
    ("motovla-rh-paper-s1_3000", "MotoVLA (R + H), stage 1 trains the VLM decoder (paper), 3000 steps"),
    ("motovla-rh_3000", "MotoVLA (R + H), stage 1 with the VLM frozen (default now), 3000 steps"),
    ("pi0_1500cosine", "pi0 (B), 1500 steps, cosine decay"),
]
TASKS = ["red_cube_on_plate", "green_cube_in_basket", "blue_cube_on_towel", "stack_red_on_yellow",
         "knock_over_can", "push_button", "red_cube_in_cup"]


def pct(x: float) -> str:
    return f"{100 * x:.1f}"


def table(prefix: str, extra=()) -> str:
    head = ["row", "in-domain success", "reached", "grasped", *TASKS[4:], "out-of-domain success", "n per task"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for stem, name in [*ROWS, *extra]:
        path = HERE / f"{prefix}{stem}.json" if not stem.startswith("/") else Path(stem)
        if not path.exists():
            continue
        d = json.loads(path.read_text())
        i, o, t = d["means"]["in_domain"], d["means"]["out_of_domain"], d["tasks"]
        cells = [name, f"{pct(i['success'])} ± {pct(i['se'])}", pct(i["reached"]), pct(i["grasped"]),
                 *[f"{pct(t[k]['success'])} ± {pct(t[k]['se'])}" for k in TASKS[4:]],
                 f"{pct(o['success'])} ± {pct(o['se'])}", str(t[TASKS[0]]["n"])]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


if __name__ == "__main__":
    random = HERE.parent / "stage12" / "gripper_state" / "filled" / "eval_eval24_random.json"
    print("validation seeds (choosing settings), 12 episodes per task\n")
    print(table("eval_val12_"))
    print("\nevaluation seeds, 24 episodes per task\n")
    print(table("eval24_", extra=[(str(random), "random actions (the floor)")]))
