# What `sofdata demo` runs: a small but real end-to-end SOF run on built-in MetaWorld data,
# tiny presets, a few minutes on 2 CPU cores. Paths are relative to the demo's --out folder.
name: demo
description: end-to-end SOF on 3 MetaWorld tasks with tiny presets
store: store.zarr
runs: runs
sources:
  - kind: metaworld
    options: {tasks: [handle-press, drawer-open, door-open], episodes: 10, labeled: 4, size: 64, camera: corner}
# Measured on the demo data (issue 15, 20 rollouts/task): Flow2Action trained on the tokenizer's
# reconstructions (inputs: recon) and greedy skill decoding took SOF from 0.47 to 0.75-0.80 (BC 0.85);
# flow over frames 0.1 s apart (flow.gap_seconds: 0.1) raised the flow signal but not the success rate.
# Also measured on the demo data (F2A 1200 steps, 3 F2A seeds x 60 rollouts unless noted), none beat the
# defaults (SOF 0.84 +- 0.03, BC 0.86 +- 0.03): execute_steps 4 (SOF 0.83, BC 0.87), beam decoding (0.78,
# 1 seed), gap-8 flow with F2A 1200 (0.68, 1 seed), train-flow2action inputs: policy (0.81), frame_size: 32
# (0.80, 2 seeds).
# Measured on 2026-12-17 with causal_decode + plan_steps 8 (issue 15; on MT9-cpu they took SOF from 0.61 to 0.70
# over 3 seeds): SOF 1.00 vs BC 0.87 at 5 rollouts per task.
stages:
  flow: {estimator: dis, preset: medium}
  train-tokenizer: {preset: tiny, steps: 500, causal_decode: true}
  tokenize: {stride: 1}
  train-policy: {preset: tiny, steps: 400}
  train-flow2action: {preset: tiny, steps: 1200, inputs: recon, plan_steps: 8}
  train-bc: {preset: tiny, steps: 400}
  evaluate: {env: metaworld, policies: [sof, bc], episodes: 5, size: 64, max_steps: 200, videos: 1, decoding: greedy}
