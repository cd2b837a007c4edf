# The paper's main finding under its second algorithm: SAC on HalfCheetah with the baseline and the three
# auxiliary tasks x 3 seeds, 100k steps (10k of them the random warm-up), the authors' preset (SAC with a fixed
# temperature 0.05, evaluated over 100 episodes), evaluated every 5k. Questions (docs/reproductions.md): do the
# tasks beat the baseline under SAC as under TD3, is rwp the weakest, do fsp and fsdp differ. The paper's text
# gives no training length (1M steps is the authors' code's default); this is the first tenth of that.
# Cost (`auxrl submit experiments/halfcheetah_sac_100k.yaml --dry-run` on each kind, orchestrator/costs.py's
# rates): 17.1 CPU-h on an AVX2-only AMD EPYC, 3.9 on an AVX512-BF16 EPYC, 7.7 on an AMX Xeon.
# Split: `--shards 6`, two trials each (shards 1-3 two OFENet trials, 4-6 one OFENet trial and one baseline),
# each run from a clean worktree of one commit with `scripts/long-grid start SPEC COMMIT --shard K/6`, its
# export committed under docs/reproductions/halfcheetah_sac_100k/exports/ as it finishes.
name: halfcheetah_sac_100k
preset: authors
grid:
  env: [HalfCheetah-v5]
  algo: [sac]
  aux: [none, rwp, fsp, fsdp]
  seed: [0, 1, 2]
train: {steps: 100000, eval_every: 5000}
execution: {max_concurrent: 2, checkpoint_every: 2500}
