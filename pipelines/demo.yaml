# What `sofdata demo` runs: a small but real end-to-end SOF run on built-in MetaWorld data,
# tiny presets, a few minutes on 2 CPU cores. Paths are relative to the demo's --out folder.
# Results and the levers measured on this data: docs/results/demo.md.
name: demo
description: end-to-end SOF on 3 MetaWorld tasks with tiny presets
store: store.zarr
runs: runs
sources:
  - kind: metaworld
    options: {tasks: [handle-press, drawer-open, door-open], episodes: 10, labeled: 4, size: 64, camera: corner}
stages:
  flow: {estimator: dis, preset: medium}
  train-tokenizer: {preset: tiny, steps: 500, causal_decode: true}
  tokenize: {stride: 1}
  train-policy: {preset: tiny, steps: 400}
  train-flow2action: {preset: tiny, steps: 1200, inputs: recon, plan_steps: 8}
  train-bc: {preset: tiny, steps: 400}
  evaluate: {env: metaworld, policies: [sof, bc], episodes: 5, size: 64, max_steps: 200, videos: 1, decoding: greedy}
