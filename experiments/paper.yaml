# The paper's full grid (Lange et al., Sects. 4-5): five environments x {TD3, SAC} x
# {baseline, rwp, fsp, fsdp} x 5 seeds = 200 trials, plus FetchSlideDense with HER x {TD3, SAC}
# x the same tasks x 5 seeds = 40 more (240 in all). OFENet widths default to each env's
# Table 1 defaults; warm-ups follow Sect. 5 (1,000 steps for Pendulum, 10,000 otherwise).
# Training lengths follow the original OFENet paper (1M steps; 3M for Humanoid): the paper's text gives
# none, and 1M steps is also the authors' code's default (TD3 main.py, SAC train.yaml); Pendulum is
# solved long before, so it runs 50k. Preset `authors` (workers/presets.py, docs/fidelity.md): the
# authors' code's settings (SAC with a fixed temperature 0.05 and 100 evaluation episodes, TD3 with
# 10; OFENet's Adam at 1e-3; SAC's replay keeps every step) on the protocol the paper's text states
# (one batch per step shared by OFENet and the agent, Table 1's widths for both agents, actions
# scaled to the env's bounds). The text is the specification, so it wins where it speaks; where it
# is silent the code does; and every earlier reproduction ran this preset. `preset: authors-code`
# runs the code's own protocol instead (separate batches, SAC max_action 1.0, SAC Fetch 6 x 40).
# Fetch is evaluated over 100 episodes (of 50 steps) and scored, as the authors did, by success at
# any step of an episode (score: success_any, FetchSlide's default); fsp/fsdp predict all 31 dims.
# Humanoid observes no contact forces (Table 1's 292 dims, 270 on v5).
# `auxrl submit experiments/paper.yaml --dry-run` prints all of it and the cost.
name: paper
preset: authors
grid:
  - env: [Pendulum-v1, Hopper-v2, HalfCheetah-v2, Humanoid-v2, FetchSlideDense-v1]
    algo: [td3, sac]
    aux: [none, rwp, fsp, fsdp]
    seed: [0, 1, 2, 3, 4]
    her: [false]
  - env: [FetchSlideDense-v1]
    algo: [td3, sac]
    aux: [none, rwp, fsp, fsdp]
    seed: [0, 1, 2, 3, 4]
    her: [true]
train: {steps: 1000000, eval_every: 10000}
sac: {eval_episodes: 100}   # the preset's too; written out because Fig. 4's SAC curves rest on it
her_config: {n_sampled_goal: 4}   # 'future' strategy; HER runs' agent settings: workers/her.py
overrides:
  Pendulum-v1: {train: {steps: 50000, eval_every: 1000}}
  Humanoid-v2: {train: {steps: 3000000}}
  FetchSlideDense-v1: {train: {eval_episodes: 100}, score: success_any}
resources: {cpu: 1, gpu: 0}
execution: {max_concurrent: 0, max_failures: 2, checkpoint_every: 10000}
