# BridgeData V2 raw folders: skill discovery on real-robot video (the paper's analysis).
#   sofdata run bridge --set sources.0.paths=[/data/bridge_raw]
# Tutorial: docs/tutorials/bridge-gallery.md.
name: bridge
description: flow and skill tokens for BridgeData V2
store: data/bridge.zarr
runs: runs/bridge
sources:
  - kind: bridge
    paths: [data/bridge_raw]
    options: {camera: images0}
    resize: 128x160
stages:
  flow: {estimator: auto, preset: medium}
  train-tokenizer: {preset: cpu, steps: 2400, precision: bf16}
  tokenize: {stride: 1}
  train-policy: {preset: paper, steps: 1050, precision: bf16}
