# The main finding (TD3 on HalfCheetah) on one commit, with curves that stay: TD3 with the baseline, rwp,
# fsp and the combination fsp+rwp (OFENet trained on the sum of both losses, weight 1 each) x 3 seeds, 100k
# steps (10k of them the random warm-up), the authors' preset, evaluated every 5k over 10 episodes. It reads
# the combination against its parts on one code. The paper's text gives no training length (1M steps is the
# authors' code's default); this is the first tenth of that.
# Cost (`auxrl submit experiments/halfcheetah_td3_100k.yaml --dry-run` on each kind, orchestrator/costs.py's
# rates): 12.5 CPU-h on an AVX2-only AMD EPYC, 3.0 on an AVX512-BF16 EPYC, 5.8 on an AMX Xeon.
# Split: `--shards 6`, two trials each, run as halfcheetah_sac_100k.yaml's; exports under
# docs/reproductions/halfcheetah_td3_100k/exports/.
name: halfcheetah_td3_100k
preset: authors
grid:
  env: [HalfCheetah-v5]
  algo: [td3]
  aux: [none, rwp, fsp, fsp+rwp]
  seed: [0, 1, 2]
train: {steps: 100000, eval_every: 5000}
execution: {max_concurrent: 2, checkpoint_every: 2500}
