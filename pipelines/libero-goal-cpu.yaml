# LIBERO-GOAL at a CPU-feasible scale, SOF vs BC, on scripted demonstrations made here (extra sofdata[libero]):
# 6 LIBERO-GOAL tasks, 30 episodes per task of which 10 action-labeled, 64x64 agentview frames, tiny presets,
# evaluated from the suite's first 10 init states per task (LIBERO's check_success, 300-step limit).
# The demos are written as LIBERO-layout HDF5 files under hdf5_dir, then read like downloaded ones.
#   sofdata run libero-goal-cpu
# Results, cost and rendering notes: docs/results/libero.md.
name: libero-goal-cpu
description: SOF vs BC on 6 scripted LIBERO-GOAL tasks at CPU scale
store: data/libero-goal-cpu.zarr
runs: runs/libero-goal-cpu
workers: 2
sources:
  - kind: libero-sim
    options:
      hdf5_dir: data/libero-goal-cpu-hdf5
      suite: libero_goal
      tasks: [put_the_bowl_on_the_plate, put_the_bowl_on_the_stove, put_the_bowl_on_top_of_the_cabinet,
              put_the_cream_cheese_in_the_bowl, put_the_wine_bottle_on_top_of_the_cabinet,
              put_the_wine_bottle_on_the_rack]
      episodes: 30
      labeled: 10
      size: 64
      render: lean  # was fast (the 0.18 / 0.28 above): lean renders other pixels, same scene (bench libero-sim)
stages:
  flow: {estimator: dis, preset: medium}
  train-tokenizer: {preset: tiny, steps: 1500}
  tokenize: {stride: 1}
  train-policy: {preset: tiny, steps: 1500}
  train-flow2action: {preset: tiny, steps: 1500, inputs: recon}
  train-bc: {preset: tiny, steps: 1500}
  evaluate: {env: libero, suite: libero_goal, policies: [sof, bc], init_states: 10, size: 64, videos: 1, decoding: greedy}
