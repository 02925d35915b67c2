# LIBERO-GOAL HDF5 files from a folder you downloaded (one file per task, the official datasets),
# evaluated in LIBERO from all 50 init states of the 10 tasks (7-14 hours on 2 CPU cores):
#   sofdata run libero-goal --set sources.0.paths=[/data/libero_goal]
# Tutorial: docs/tutorials/libero-benchmark.md; results: docs/results/libero.md.
name: libero-goal
description: SOF vs BC on the LIBERO-GOAL demonstrations, evaluated in LIBERO
store: data/libero-goal.zarr
runs: runs/libero-goal
sources:
  - kind: libero
    paths: [data/libero_goal]
    options: {camera: agentview_rgb}
    resize: 128x128
stages:
  flow: {estimator: auto, preset: medium}
  train-tokenizer: {preset: cpu, steps: 2400, precision: bf16}
  tokenize: {stride: 1}
  train-policy: {preset: paper, steps: 1050, precision: bf16}
  train-flow2action: {preset: paper, steps: 1200}
  train-bc: {preset: paper, steps: 1200}
  evaluate: {env: libero, suite: libero_goal, policies: [sof, bc], init_states: 50, size: 128, videos: 1, decoding: greedy}
