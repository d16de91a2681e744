"""The transfer experiment's contrasts (evaluate/contrasts.py) against answers known in advance."""
import numpy as np
import pytest

from minimotovla.evaluate import contrasts as ct
from minimotovla.utils import BadInput

TASKS = ("slide_red_cube_away", "press_button_twice", "turn_blue_cube", "wipe_towel")


def _runs(tmp_path, table: dict, k: int = 40) -> dict:
    """Run folders of rows: table[row] = function (seed, task index, scene) -> success."""
    runs = {}
    for row, f in table.items():
        for s in range(3):
            folder = tmp_path / row / f"seed{s}"
            folder.mkdir(parents=True)
            lines = ["task,seed,success,steps"] + [f"{t},{1000 + j},{bool(f(s, i, j))},60"
                                                    for i, t in enumerate(TASKS) for j in range(k)]
            (folder / "episodes.csv").write_text("\n".join(lines) + "\n")
            runs.setdefault(row, {})[s] = folder
    return runs


def test_the_primary_contrasts_answer_as_constructed(tmp_path):
    """A row that always succeeds on the human-only tasks against rows that never do: the difference is 1 with
    an interval of [1, 1], answer yes; a row identical to another differs by 0 with the interval [0, 0] (the
    draws are paired across rows); a row's mean is the share of its successes."""
    rng = np.random.default_rng(0)
    coin = {(s, i, j): rng.random() < 0.3 for s in range(3) for i in range(4) for j in range(40)}
    def robot(s, i, j):                                   # the human-only tasks never, wipe_towel by coin
        return i == 3 and coin[(s, i, j)]

    runs = _runs(tmp_path, {"motovla-rh": lambda s, i, j: i < 3 or coin[(s, i, j)], "pi0": robot,
                            "motovla-rh-lto": robot, "motovla-r": robot})
    res = ct.contrasts(runs, TASKS, draws=500)
    human = next(c for c in res["primary"] if c["name"] == "human-video transfer")
    assert human["mean"] == 1.0 and human["answer"] == "yes"
    assert all(d["ci"] == [1.0, 1.0] for d in human["differences"])
    robot = [c for c in res["primary"] if c["tasks"] == ["wipe_towel"]]
    assert len(robot) == 2 and all(c["answer"] == "no" for c in robot)
    assert all(d["diff"] == 0 and d["ci"] == [0.0, 0.0] for c in robot for d in c["differences"])
    share = np.mean([coin[(s, 3, j)] for s in range(3) for j in range(40)])
    assert res["cells"]["pi0"]["wipe_towel"]["mean"] == pytest.approx(share)
    assert "| human-video transfer |" in ct.markdown(res, {"pi0": "pi0 (B)"})


def test_the_interval_matches_the_binomial_one_for_independent_coin_flips(tmp_path):
    """Seeds that do not differ (one coin for every episode): the bootstrap interval of a task's mean is close to
    the normal one, p +- 1.96 sqrt(p (1 - p) / N) over all N = seeds x scenes episodes, and the seed spread is
    about the binomial one."""
    rng = np.random.default_rng(1)
    coin = {(s, i, j): rng.random() < 0.4 for s in range(3) for i in range(4) for j in range(200)}
    runs = _runs(tmp_path, {"pi0": lambda s, i, j: coin[(s, i, j)]}, k=200)
    res = ct.contrasts(runs, TASKS, draws=4000)
    cell = res["cells"]["pi0"]["slide_red_cube_away"]
    p, n = cell["mean"], 600
    half = 1.96 * np.sqrt(p * (1 - p) / n)
    assert cell["ci"][0] == pytest.approx(p - half, abs=0.015) and cell["ci"][1] == pytest.approx(p + half, abs=0.015)
    x = np.array([[coin[(s, 0, j)] for j in range(200)] for s in range(3)], float)
    assert cell["seed_sd"] == pytest.approx(x.mean(axis=1).std(ddof=1))
    assert cell["binomial_sd"] == pytest.approx(np.sqrt(p * (1 - p) / 200))


def test_runs_on_other_scenes_or_damaged_files_are_refused(tmp_path):
    runs = _runs(tmp_path, {"pi0": lambda s, i, j: 1, "motovla-rh": lambda s, i, j: 0})
    text = (runs["pi0"][1] / "episodes.csv").read_text().replace(",1000,", ",999,")
    (runs["pi0"][1] / "episodes.csv").write_text(text)
    with pytest.raises(BadInput, match="same scenes"):
        ct.contrasts(runs, TASKS, draws=10)
    (runs["pi0"][1] / "episodes.csv").write_text("task,seed,success\nnot_a_task,1,True\n")
    with pytest.raises(BadInput, match="line 2 is not an episode"):
        ct.contrasts(runs, TASKS, draws=10)
