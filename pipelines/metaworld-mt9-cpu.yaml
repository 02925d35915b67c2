# The paper's MT9 split at CPU scale: 9 MetaWorld tasks, 30 episodes per task of which 10 action-labeled,
# 64x64 frames, tiny presets, 3 training seeds, SOF vs BC over 25 seeded rollouts per task.
#   sofdata run metaworld-mt9-cpu        (about 36-53 minutes on 2 cores from an empty folder)
# Results, the runs behind each option here, and the levers measured and not adopted:
# docs/results/metaworld.md.
name: metaworld-mt9-cpu
description: SOF vs BC on the 9 MetaWorld tasks at CPU scale
store: data/metaworld-mt9-cpu.zarr
runs: runs/metaworld-mt9-cpu
# Two processes for ingest and the rollouts (same results as one).
workers: 2
seeds: [0, 1, 2]
sources:
  - kind: metaworld
    options:
      tasks: [door-open, door-close, bin-picking, box-close, drawer-open, faucet-close, faucet-open, handle-press, assembly]
      episodes: 30
      labeled: 10
      size: 64
      camera: corner
stages:
  flow: {estimator: dis, preset: medium, gap_seconds: 0.05}
  train-tokenizer: {preset: tiny, steps: 1500, causal_decode: true}
  tokenize: {stride: 1}
  train-policy: {preset: tiny, steps: 1500}
  train-flow2action: {preset: tiny, steps: 1500, inputs: policy, plan_steps: 8, pseudo_label: true, decoding: expected}
  train-bc: {preset: tiny, steps: 1500}
  evaluate: {env: metaworld, policies: [sof, bc], episodes: 25, size: 64, max_steps: 500, videos: 1, decoding: expected,
             temporal_ensemble: true, execute_steps: 4}
