# The paper's multi-task MetaWorld setting (MT9): per task 50 action-free videos
# and 10 action-labeled trajectories, corner camera, 25 seeded evaluation rollouts.
# CPU-feasible presets; on a GPU set e.g. --set train-tokenizer.preset=paper. Unmeasured so far;
# the CPU-scale file's results: docs/results/metaworld.md.
name: metaworld-mt9
description: SOF on 9 MetaWorld tasks, the paper's headline table
store: data/metaworld-mt9.zarr
runs: runs/metaworld-mt9
sources:
  - kind: metaworld
    options:
      tasks: [door-open, door-close, bin-picking, box-close, drawer-open, faucet-close, faucet-open, handle-press, assembly]
      episodes: 60
      labeled: 10
      size: 128
      camera: corner
stages:
  # Flow over frames 0.05 s apart (4 at MetaWorld's 80 Hz): measured on MT9-cpu (docs/results/metaworld.md),
  # consecutive frames' motion is below the estimator's noise floor.
  flow: {estimator: auto, preset: medium, gap_seconds: 0.05}
  train-tokenizer: {preset: cpu, steps: 2400, precision: bf16}
  tokenize: {stride: 1}
  train-policy: {preset: paper, steps: 1050, precision: bf16}
  train-flow2action: {preset: paper, steps: 1200}
  train-bc: {preset: paper, steps: 1200}
  evaluate: {env: metaworld, policies: [sof, bc], episodes: 25, size: 128, videos: 1}
