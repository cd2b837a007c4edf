# A grid that finishes in a few minutes on 2 cores: the README's quick-start job. Trials are
# long enough (3,000 steps, ~20-35 s) that Ray's per-trial start-up does not dominate.
name: smoke
grid:
  env: [Pendulum-v1]
  algo: [td3, sac]
  aux: [none, fsp]
  seed: [0, 1]
train: {steps: 3000, eval_every: 1000, eval_episodes: 5, warmup_steps: 1000, log_every: 500}
resources: {cpu: 1, gpu: 0}
execution: {max_concurrent: 2, max_failures: 2}
