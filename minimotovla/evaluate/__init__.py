"""Closed-loop evaluation: a policy acts in the simulator until the task succeeds or time runs out.

    from minimotovla.evaluate import PolicySpec, evaluate, rollout_episode
    res = rollout_episode(PolicySpec("expert"), "red_cube_on_plate", seed=1_000_000)
    summary = evaluate(PolicySpec("random"), ["red_cube_on_plate", "push_button"], episodes=24, out_dir="out")

Files: ``policy.py`` (the Policy interface, the expert and random policies, the
picklable PolicySpec), ``seeds.py`` (evaluation and validation seed ranges),
``metrics.py`` (partial progress flags), ``rollout.py`` (one episode),
``runner.py`` (many episodes in worker processes), ``batched.py`` (many worlds side by side,
one batched policy call per decision), ``speed.py`` (episodes per second), ``report.py`` (rates, means,
the table), ``video.py`` and ``files.py`` (what is written), ``cli.py``
(``python -m minimotovla evaluate``). The method's side: ``docs/method.md``, section 9.
"""
from .policy import ExpertPolicy, Policy, PolicySpec, RandomPolicy
from .rollout import MAX_STEPS, EpisodeResult, rollout_episode
from .runner import evaluate
from .seeds import VALIDATION_SEED_START, check_eval_seeds

__all__ = ["Policy", "PolicySpec", "ExpertPolicy", "RandomPolicy", "EpisodeResult", "rollout_episode", "MAX_STEPS",
           "evaluate", "VALIDATION_SEED_START", "check_eval_seeds"]
