# FetchSlideDense without HER (Sect. 6), sized to end inside one 3-hour session on this VM's 2 cores.
# Same cells and protocol as experiments/fetchslide_td3.yaml (TD3 x {none, rwp, fsp, fsdp} x seed 0,
# preset `authors`, success_any over 100 evaluation episodes every 10k steps, 10k random warm-up steps);
# only the budget differs, and the reason is the machine, not the method.
#
# Why 80k. The 300k pilot ran three times (from 2026-12-17 and twice on 2026-12-22) and lost its store
# and checkpoints each time the session's VM was replaced: a new VM carries a worktree's small files (its
# log, Tune's experiment-state JSON) but not `mlflow.db`, the trials' checkpoints or the replay segments.
# Its furthest run (baseline finished at 300k, rwp/fsp/fsdp at 120k) survives only as the last result
# Tune keeps per trial: docs/reproductions.md. A grid that must end inside one session gets the session's
# 2 cores for about 2 h 15 min: measured here (AMD EPYC, AVX2, fp32), an OFENet trial makes 7.6-11 env
# steps/s at half a core beside three others and the baseline 20-38, so 3 x 80k OFENet steps and 80k
# baseline steps are about 2 h of both cores, with evaluations and the driver's own share.
#
# What it can say. Whether success rises above its step-0 level (0.03 in the pilot) in the first 80k
# steps, whether rwp's auxiliary loss learns anything on a reward that is constant within an episode until
# the puck moves, and whether the baseline succeeds. What it cannot say: the paper's text gives no training
# length (1M steps is the authors' code's default) and does not say when success appears, so success at the
# step-0 level at 80k (or at the pilot's 120k) refutes nothing. Only fsp and fsdp never above that level
# (a still arm's success, which depends on the seed: benchmarks/goal_floor.py) in every seed of a 1M-step
# grid would speak against the claim, about 12.6 h per OFENet trial on one of these cores: that needs a
# machine whose state outlives a session.
# Results: docs/reproductions.md, docs/reproductions/fetchslide_td3_80k/.
name: fetchslide_td3_80k
preset: authors
grid:
  env: [FetchSlideDense-v4]
  algo: [td3]
  aux: [none, rwp, fsp, fsdp]
  seed: [0]
  her: [false]
train: {steps: 80000, eval_every: 10000, eval_episodes: 100}
score: success_any
# All four at once, half a core each: every cell's curve grows from the start, so a run cut short still
# holds all four as far as they got. A checkpoint every 5k steps bounds what a killed driver loses.
resources: {cpu: 0.5}
execution: {max_concurrent: 4, checkpoint_every: 5000}
