# The paper's Pendulum panel at CPU scale: TD3 and SAC with the baseline and the three auxiliary
# tasks x 2 seeds, the authors' preset (SAC: fixed temperature 0.05, evaluated over 100 episodes),
# 10k steps (1k of them the random warm-up). The paper finds little or no gain from OFENet here.
# Results: README "Reproductions" (docs/reproductions/pendulum_cpu/). Cost (`--dry-run` on each kind,
# orchestrator/costs.py's rates): 0.9 CPU-h on an AVX2-only AMD EPYC, 0.2 on an AVX512-BF16 EPYC, 0.4 on an
# AMX Xeon. Rerun on 2026-12-24 (the fourth fidelity pass) in 2 shards of 8 trials (`scripts/long-grid start SPEC
# COMMIT --shard K/2`), each shard's export committed under docs/reproductions/pendulum_cpu/exports/.
name: pendulum_cpu
preset: authors
grid:
  env: [Pendulum-v1]
  algo: [td3, sac]
  aux: [none, rwp, fsp, fsdp]
  seed: [0, 1]
train: {steps: 10000, eval_every: 500}
execution: {max_concurrent: 2}
