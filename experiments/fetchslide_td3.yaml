# The paper's most striking claim at CPU scale (Sect. 6): on FetchSlideDense *without HER*, baseline TD3
# learns nothing, rwp cannot learn (the dense reward, minus the puck's distance to the goal, is constant
# until the arm touches the puck), and TD3 "becomes at least partially solvable" with fsp or fsdp.
# TD3 x {none, rwp, fsp, fsdp} x seed 0, the authors' preset, scored by success at any step of an episode
# (success_any, FetchSlide's default) over 100 evaluation episodes of 50 steps, every 10k steps (the
# authors' protocol), warm-up 10k random steps.
#
# Budget, and why it is a pilot. Measured here (2-core AMD EPYC, AVX2, fp32, 2026-12-17): a TD3+OFENet
# trial ~30 env steps/s beside another, the baseline ~100 (`auxrl submit ... --dry-run` prices it), so
# 300k steps are ~2.8 h per OFENet trial and ~5 h for the grid on 2 free cores. The paper's text gives no
# training length (1M steps is the authors' code's default) and does not say when success appears, so
# success 0 at 300k refutes nothing: only a run to 1M (~9 h per OFENet trial here) with 0 success in every
# seed would speak against the claim, and one seed cannot carry "partially solvable" either way. This grid
# answers the pilot's questions: does fsp or fsdp show success above 0 within 300k, does rwp's auxiliary
# loss learn anything on a near-constant reward, does the baseline ever succeed. Where fsp or fsdp
# succeeds, the next grid (a new name: --resume cannot lengthen train.steps) runs more seeds longer. Run
# in the background from a clean worktree of one commit: `scripts/long-grid start
# experiments/fetchslide_td3.yaml` (docs/reproductions.md, "Long grids").
# It needs its state to outlive ~14 h of 2 cores: three runs here lost theirs with the session's VM
# (docs/reproductions.md). Where a session may get a new machine, experiments/fetchslide_td3_80k.yaml is
# the same grid sized to end inside one session.
# Results: docs/reproductions.md.
name: fetchslide_td3
preset: authors
grid:
  env: [FetchSlideDense-v4]
  algo: [td3]
  aux: [none, rwp, fsp, fsdp]
  seed: [0]
  her: [false]
train: {steps: 300000, eval_every: 10000, eval_episodes: 100}
score: success_any
# All four at once, half a core each (torch keeps 1 thread): on 2 cores the grid's throughput is the same
# as two at a time, and every task's curve grows from the start, so a grid cut short (a session's machine
# gone) still holds all four cells as far as they got, the baseline's included.
resources: {cpu: 0.5}
execution: {max_concurrent: 4, checkpoint_every: 10000}
