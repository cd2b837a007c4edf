"""The success a goal env gives for nothing: a still arm (zero action) on a trial's evaluation episodes.

Every evaluation of a trial resets episode ``ep`` from the same seed (workers/evaluation.py), so the episodes
in which a still arm succeeds count as successes at every evaluation of a policy that leaves the object alone.
That is the floor of the score: a curve flat at it says the policy never moved the object into the goal, not
that it succeeded now and then. An episode counts either because its goal starts within the success threshold
of the object, or because the object, left alone, drifts into it during the episode (``--per-episode`` says
which: each floor episode's start and end distance and the first step with is_success).

    python benchmarks/goal_floor.py [--env FetchSlideDense-v4] [--seeds 0-4] [--episodes 100] [--per-episode]

Measured 2026-12-23 (FetchSlideDense-v4, gymnasium-robotics 1.4, seed 0, 100 episodes): 3 episodes
(61, 80, 97), so 0.03, the level at which fsp's and fsdp's curves stay flat in fetchslide_td3_80k.
Measured 2026-12-24 with --seeds 0-4 --per-episode (benchmarks/results/goal_floor_per_seed.txt): floors
0.03 / 0 / 0 / 0.01 / 0 for seeds 0-4. Of seed 0's three episodes only 80 starts within the 5 cm threshold
(4.11 cm); 61 and 97 start at 5.28 and 5.33 cm and the untouched puck drifts in (is_success from steps 28
and 43 of 50). Seed 3's one, episode 18, starts within it (4.34 cm).
"""

from __future__ import annotations

import argparse
from typing import NamedTuple

import numpy as np

from workers.config import TrialConfig
from workers.envs import make_env
from workers.evaluation import Evaluator
from workers.seeding import SeedStream, reset_seed


class FloorEpisode(NamedTuple):
    """One evaluation episode of a still arm, traced step by step."""
    episode: int
    start_distance: float
    """|achieved_goal - desired_goal| after the reset (m)."""
    end_distance: float
    """|achieved_goal - desired_goal| after the last step (m)."""
    first_success: int | None
    """First step (1-based) whose info has is_success; None where none has."""
    success_last: bool
    """is_success at the episode's last step."""
    length: int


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


def still_arm_episodes(env_id: str, seed: int, episodes: list[int]) -> list[FloorEpisode]:
    """Episodes ``episodes`` of a trial of ``seed``'s evaluation, reset as its evaluator resets them
    (workers/evaluation.py), stepped with a zero action and traced: start distance, first success."""
    env, info = make_env(env_id)
    if not info.goal_env:
        env.close()
        raise SystemExit(f"{env_id} is not a goal env: no distance to a goal to trace")
    dims = env.key_dims  # FlattenGoalObservation: observation, achieved_goal, desired_goal in that order
    achieved = slice(dims["observation"], dims["observation"] + dims["achieved_goal"])
    desired = slice(achieved.stop, achieved.stop + dims["desired_goal"])
    zero = np.zeros(info.act_dim, np.float32)
    traced = []
    try:
        for ep in episodes:
            obs, _ = env.reset(seed=reset_seed(seed, SeedStream.EVAL_RESET, ep))
            start = float(np.linalg.norm(obs[achieved] - obs[desired]))
            first, length, success = None, 0, False
            done = False
            while not done:
                obs, _, terminated, truncated, step_info = env.step(zero)
                length += 1
                success = bool(step_info.get("is_success", False))
                if success and first is None:
                    first = length
                done = terminated or truncated
            end = float(np.linalg.norm(obs[achieved] - obs[desired]))
            traced.append(FloorEpisode(ep, start, end, first, success, length))
    finally:
        env.close()
    return traced


def parse_seeds(text: str) -> list[int]:
    """'0-4' or '0,2,3' (or one seed) as a list of seeds."""
    seeds: list[int] = []
    for part in text.split(","):
        low, _, high = part.partition("-")
        seeds.extend(range(int(low), int(high or low) + 1))
    return seeds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="FetchSlideDense-v4")
    parser.add_argument("--seed", type=int, default=None, help="one trial seed (same as --seeds N)")
    parser.add_argument("--seeds", default="0", help="trial seeds (their evaluation episodes' seeds): 0-4 or 0,2")
    parser.add_argument("--episodes", type=int, default=100, help="train.eval_episodes")
    parser.add_argument("--per-episode", action="store_true",
                        help="each floor episode's start distance and first successful step (goal envs)")
    args = parser.parse_args()
    seeds = [args.seed] if args.seed is not None else parse_seeds(args.seeds)
    threshold = None
    if args.per_episode:
        env, info = make_env(args.env)
        threshold = getattr(env.unwrapped, "distance_threshold", None)
        env.close()
        if not info.goal_env:
            parser.error(f"--per-episode: {args.env} is not a goal env (no distance to a goal to trace)")
    for seed in seeds:
        anywhere, last = still_arm_successes(args.env, seed, args.episodes)
        print(f"{args.env}, seed {seed}, {args.episodes} evaluation episodes, a still arm:")
        print(f"  success_any  {len(anywhere) / args.episodes:.2f}  (episodes {anywhere})")
        print(f"  success_rate {len(last) / args.episodes:.2f}  (episodes {last})")
        if not args.per_episode:
            continue
        traced = still_arm_episodes(args.env, seed, sorted(set(anywhere) | set(last)))
        if [t.episode for t in traced if t.first_success is not None] != anywhere:
            raise SystemExit("the traced episodes disagree with the evaluator's: the resets differ")
        for t in traced:
            side = "" if threshold is None else (
                f" ({'within' if t.start_distance < threshold else 'outside'} the {100 * threshold:.0f} cm threshold)")
            print(f"    episode {t.episode:3d}: starts {100 * t.start_distance:.2f} cm from the goal{side}, "
                  f"ends {100 * t.end_distance:.2f} cm, is_success from step {t.first_success} of {t.length}, "
                  f"at the last step: {'yes' if t.success_last else 'no'}")

if __name__ == "__main__":
    main()
