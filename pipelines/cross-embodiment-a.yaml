# Cross-embodiment setting (a) on robosuite (issue 44): one skill space from the videos of two arms (Panda, Sawyer;
# scripted Lift and Stack, 20 episodes per arm and task, 10 labeled, 64x64), the skill policy trained on the Panda's
# episodes only, evaluated on both arms, each driven by its own Flow2Action; beside it the `topline` ablation (skill
# policy on both arms) and BC on the Panda's labeled episodes. Tiny presets, 3 seeds, 10 rollouts per (arm, task).
#   sofdata run cross-embodiment-a        (extra sofdata[libero] brings robosuite 1.4)
# Table: runs/cross-embodiment-a/ablations.md; what was measured: docs/results/robosuite.md.
name: cross-embodiment-a
description: skill policy on the Panda's videos, evaluated on Panda and Sawyer with each arm's Flow2Action
store: data/cross-embodiment-a.zarr
runs: runs/cross-embodiment-a
workers: 2
threads: 1  # one intra-op thread per training run: ~10x faster than 2 on a loaded 2-core machine (libero.md)
seeds: [0, 1, 2]
sources:
  - kind: robosuite-sim
    options: {robots: [Panda, Sawyer], tasks: [Lift, Stack], episodes: 20, labeled: 10, size: 64}  # 10 (was 5): robosuite.md
stages:
  flow: {estimator: dis, preset: medium}
  train-tokenizer: {preset: tiny, steps: 1500}
  tokenize: {stride: 1}
  train-policy: {preset: tiny, steps: 1000, embodiment: Panda}
  train-flow2action: {preset: tiny, steps: 1000, inputs: recon, arms: [Panda, Sawyer]}
  train-bc: {preset: tiny, steps: 1000, embodiment: Panda}
  evaluate: {env: robosuite, robots: [Panda, Sawyer], policies: [sof, bc], episodes: 10, videos: 1, decoding: greedy}
ablations:
  - name: topline
    policy: sof
    description: the topline, the skill policy trained on both arms' videos (same tokenizer, same Flow2Action per arm)
    set: ["train-policy.embodiment=Panda,Sawyer"]
