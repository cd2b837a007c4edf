# `auxrl tune experiments/tune_widths.yaml`: Optuna over OFENet's widths (and lr), CPU-sized.
# One study per env x algo x task cell (here Pendulum x td3 x fsp), each trial averaging
# tune.seeds, ASHA stopping weak trials on env steps. Studies persist in a JournalStorage
# file under ray_results/optuna/; `--resume` adds n_trials more trials to them.
name: tune-widths
grid: {env: [Pendulum-v1], algo: [td3], aux: [fsp], seed: [0]}
train: {steps: 6000, eval_every: 1000, eval_episodes: 5, warmup_steps: 1000}
tune:
  n_trials: 8
  seeds: [0, 1]
  space:
    layers: [1, 2, 4]
    units: [5, 10, 20]
    lr: {low: 1.0e-4, high: 1.0e-3, log: true}
  objective: auc        # normalised by the cell's baseline; auxrl tune runs it first where the experiment has none
  asha: {grace_period: 3000, reduction_factor: 3}
resources: {cpu: 1, gpu: 0}
# Full size (HalfCheetah, the paper's protocol; ~1 GPU-day or many CPU-days):
# name: tune-widths-halfcheetah
# grid: {env: [HalfCheetah-v2], algo: [td3, sac], aux: [fsp, fsdp], seed: [0]}
# train: {steps: 300000, eval_every: 10000, eval_episodes: 10}
# tune:
#   n_trials: 20
#   seeds: [0, 1]
#   space: {layers: [2, 4, 6, 8], units: [10, 20, 30, 40], lr: {low: 1.0e-4, high: 1.0e-3, log: true}}
#   storage: postgresql://auxrl:auxrl@localhost:5432/optuna   # or null: JournalStorage file
#   asha: {grace_period: 100000, reduction_factor: 3}
# resources: {cpu: 1, gpu: 0.25}
