# LIBERO-GOAL at a CPU-feasible scale, SOF vs BC, on scripted demonstrations made here (extra sofdata[libero]):
# the 6 LIBERO-GOAL tasks the scripted generator covers, per task 30 successful episodes of which 10
# action-labeled (the paper: 50 action-free videos + 10 labeled), 64x64 agentview frames, tiny presets;
# evaluation from the suite's first 10 init states per task (LIBERO's check_success, 300-step limit).
# The demos are written as LIBERO-layout HDF5 files under hdf5_dir, then read like downloaded ones.
# Cost on 2 loaded cores: see the issue-19 report (state-only simulation ~4-8 s per episode,
# rendering ~0.1-0.3 s per 64x64 frame, episodes ~130-240 steps). render: fast drops MuJoCo's mirror
# reflections in generation and evaluation alike (107 -> 53 ms per 64x64 frame, measured); workers: 2
# generates two tasks at a time and runs the rollouts in two processes.
# Measured on 2026-12-16 (issue 19) with this file and --set sources.0.options.episodes=20 (10 action-free +
# 10 labeled per task), 2 cores shared with one other job: scripted success 20/22 and 20/20 on the other five
# tasks; SOF 0.18 +- 0.05 vs BC 0.28 +- 0.05 over 6 tasks x 10 init states (the paper, 10 tasks, 50 + 10
# demos: SOF 0.25, BC 0.23); stages ingest 968 s, flow 9, tokenizer 612, tokenize 15, policy 145,
# Flow2Action 134, BC 112, evaluate 422 (811 s of rollouts in 2 processes): 40 minutes, 2.0 GB peak RSS.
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
      render: fast
stages:
  flow: {estimator: dis, preset: medium}
  train-tokenizer: {preset: tiny, steps: 1500}
  tokenize: {stride: 1}
  train-policy: {preset: tiny, steps: 1500}
  train-flow2action: {preset: tiny, steps: 1500, inputs: recon}
  train-bc: {preset: tiny, steps: 1500}
  evaluate: {env: libero, suite: libero_goal, policies: [sof, bc], init_states: 10, size: 64, videos: 1, decoding: greedy}
