# LIBERO-GOAL HDF5 files from a folder you downloaded (one file per task).
#   sofdata run libero-goal --set sources.0.paths=[/data/libero_goal]
# No simulator here: the pipeline stops after training (evaluate needs LIBERO's sim).
name: libero-goal
description: SOF stages 1-3 on LIBERO-GOAL demonstrations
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
