# HalfCheetah at 200k steps on one code, with a task combination: TD3 x {none, rwp, fsp, fsdp, fsp+rwp}
# x 3 seeds, the authors' preset, evaluated every 5k over 10 episodes (as experiments/halfcheetah_cpu.yaml,
# whose 12 trials ran on f53f612, before the bf16 cast fix 83b73b0 and the bf16 self-check d87261c). Two
# questions: does the main finding (every task seed above every baseline seed) hold on today's code, and
# where does fsp+rwp (OFENet trained on the sum of both losses, weight 1 each) sit against its parts, seed
# range against seed range. Cost on a 2-core AMD EPYC (AVX2, fp32, 2026-12-17): ~30 steps/s per OFENet
# trial and ~100 for the baseline, 12 OFENet trials x 200k steps ~ 22 trial-hours, ~12 h on 2 free cores;
# run it in the background from a clean worktree of one commit (`scripts/long-grid start
# experiments/halfcheetah_combo.yaml`, docs/reproductions.md "Long grids"). A checkpoint every 2,500 steps
# (about 3 min of a trial here): a session's end or a killed driver loses what each trial did since its last
# one, about 1,250 steps on average, where 10,000 lost about 5 min of each trial (a checkpoint writes the new
# buffer segment and the model, a few MB: the FetchSlide pilot's are 10 MB each at 10,000 steps apart).
name: halfcheetah_combo
preset: authors
grid:
  env: [HalfCheetah-v5]
  algo: [td3]
  aux: [none, rwp, fsp, fsdp, fsp+rwp]
  seed: [0, 1, 2]
train: {steps: 200000, eval_every: 5000}
execution: {max_concurrent: 2, checkpoint_every: 2500}
