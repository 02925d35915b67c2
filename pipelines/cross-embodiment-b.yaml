# Cross-embodiment setting (b) on robosuite (issue 44): the tasks split between the arms, the paper's split mapped to
# scripted tasks (Sawyer: Lift, PickPlaceCan; Panda: Stack, PickPlaceMilk); one skill policy on every video, each
# arm's Flow2Action on its own tasks' labeled episodes, BC on both arms' (chosen explicitly); every (arm, task) is
# evaluated. 20 episodes per (arm, task), 5 labeled, 64x64, tiny presets, 10 rollouts per (arm, task).
#   sofdata run cross-embodiment-b        (more seeds: --set 'seeds=[0,1,2]')
# Why these tasks, what was measured: docs/results/robosuite.md.
name: cross-embodiment-b
description: disjoint task sets per arm (Sawyer Lift + PickPlaceCan, Panda Stack + PickPlaceMilk), every (arm, task)
store: data/cross-embodiment-b.zarr
runs: runs/cross-embodiment-b
workers: 2
threads: 1
seeds: [0]
sources:
  - kind: robosuite-sim
    options: {robots: [Sawyer], tasks: [Lift, PickPlaceCan], episodes: 20, labeled: 5, size: 64}
  - kind: robosuite-sim
    options: {robots: [Panda], tasks: [Stack, PickPlaceMilk], episodes: 20, labeled: 5, size: 64}
stages:
  flow: {estimator: dis, preset: medium}
  train-tokenizer: {preset: tiny, steps: 1500}
  tokenize: {stride: 1}
  train-policy: {preset: tiny, steps: 1000}
  train-flow2action: {preset: tiny, steps: 1000, inputs: recon, arms: [Panda, Sawyer]}
  train-bc: {preset: tiny, steps: 1000, embodiment: [Panda, Sawyer]}
  evaluate: {env: robosuite, robots: [Panda, Sawyer], policies: [sof, bc], episodes: 10, videos: 1, decoding: greedy}
