# A CPU-scale reproduction of the paper's HalfCheetah panel (Sect. 6, Figs. 4-5): TD3 with the
# baseline and the three auxiliary tasks x 3 seeds, the authors' preset, 200k steps (10k of them
# the random warm-up), evaluated every 5k. Hours on a 2-core machine (two trials at a time):
# `auxrl submit experiments/halfcheetah_cpu.yaml --dry-run` prints the cost; an interrupted run is
# finished with `--resume`. The paper's text gives no training length; the authors' code defaults to 1M
# steps, of which this run shows the first fifth.
# Results: README "Reproductions" (docs/reproductions/halfcheetah_cpu_200k/; the earlier 60k-step
# point, evaluated every 2.5k, is docs/reproductions/halfcheetah_cpu/).
name: halfcheetah_cpu
preset: authors
grid:
  env: [HalfCheetah-v5]
  algo: [td3]
  aux: [none, rwp, fsp, fsdp]
  seed: [0, 1, 2]
train: {steps: 200000, eval_every: 5000}
execution: {max_concurrent: 2, checkpoint_every: 10000}
