"""The success a goal env gives for nothing: a still arm (zero action) on a trial's evaluation episodes.

Every evaluation of a trial resets episode ``ep`` from the same seed (workers/evaluation.py), so the episodes
whose goal starts within the success threshold of the object count as successes at every evaluation of a
policy that leaves the object where it is. That is the floor of the score: a curve flat at it says the
policy never moved the object into the goal, not that it succeeded now and then.

    python benchmarks/goal_floor.py [--env FetchSlideDense-v4] [--seed 0] [--episodes 100]

Measured 2026-12-23 (FetchSlideDense-v4, gymnasium-robotics 1.4, seed 0, 100 episodes): 3 episodes
(61, 80, 97), so 0.03, the level at which fsp's and fsdp's curves stay flat in fetchslide_td3_80k.
"""

from __future__ import annotations

import argparse

import numpy as np

from workers.config import TrialConfig
from workers.envs import make_env
from workers.evaluation import Evaluator


def still_arm_successes(env_id: str, seed: int, episodes: int) -> tuple[list[int], list[int]]:
    """(episodes successful at some step, at the last step) with a zero action throughout, on the episodes
    a trial of ``seed`` evaluates, scored by the trial's own evaluator."""
    env, info = make_env(env_id)
    env.close()
    cfg = TrialConfig(env=env_id, algo="td3", aux="none", seed=seed, steps=1, eval_episodes=episodes)
    evaluator = Evaluator(cfg, lambda action: action)  # the zero action itself, in the env's units
    try:
        outcomes = evaluator.episodes(0, lambda obs: np.zeros((len(obs), info.act_dim), np.float32))
    finally:
        evaluator.close()
    return ([ep for ep, o in enumerate(outcomes) if o.success_any],
            [ep for ep, o in enumerate(outcomes) if o.success_last])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="FetchSlideDense-v4")
    parser.add_argument("--seed", type=int, default=0, help="the trial's seed (its evaluation episodes' seeds)")
    parser.add_argument("--episodes", type=int, default=100, help="train.eval_episodes")
    args = parser.parse_args()
    anywhere, last = still_arm_successes(args.env, args.seed, args.episodes)
    print(f"{args.env}, seed {args.seed}, {args.episodes} evaluation episodes, a still arm:")
    print(f"  success_any  {len(anywhere) / args.episodes:.2f}  (episodes {anywhere})")
    print(f"  success_rate {len(last) / args.episodes:.2f}  (episodes {last})")


if __name__ == "__main__":
    main()
