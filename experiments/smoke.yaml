# A grid that finishes in a few minutes on 2 cores: the README's quick-start job.
name: smoke
grid:
  env: [Pendulum-v1]
  algo: [td3, sac]
  aux: [none, fsp]
  seed: [0]
train: {steps: 3000, eval_every: 1000, eval_episodes: 5, warmup_steps: 1000, log_every: 500}
resources: {cpu: 1, gpu: 0}
execution: {max_concurrent: 2, max_failures: 2}
