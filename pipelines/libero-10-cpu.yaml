# LIBERO-10, the paper's long-horizon setting, at CPU scale (extra sofdata[libero]): its 4 two-stage tasks,
# 30 scripted demos each (10 labeled) written as LIBERO-layout HDF5, 64x64 lean agentview, tiny presets, init
# states 0-9. Rows SOF and BC-10; BC-30 is pipelines/libero-10-cpu-bc30.yaml (same files and init states).
# Not run at this size yet (~1.4 h of CPU). A reduced copy ran on 2026-12-22 (2 of the 4 tasks, SOF's chain at
# 500 steps, BC at 1500): SOF, BC-10 and BC-30 0/20 each, its 500-step tokenizer no better than zero flow.
#   sofdata run libero-10-cpu && sofdata run libero-10-cpu-bc30
# Results, sizes, wall times: docs/results/libero.md ("LIBERO-10, first run").
name: libero-10-cpu
description: SOF vs BC (10 and 30 labeled demos) on the paper's 4 LIBERO-10 tasks at CPU scale
store: data/libero-10-cpu.zarr
runs: runs/libero-10-cpu
workers: 2
sources:
  - kind: libero-sim
    options:
      hdf5_dir: data/libero-10-cpu-hdf5
      suite: libero_10
      tasks: [LIVING_ROOM_SCENE2_put_both_the_alphabet_soup_and_the_tomato_sauce_in_the_basket,
              KITCHEN_SCENE3_turn_on_the_stove_and_put_the_moka_pot_on_it,
              LIVING_ROOM_SCENE5_put_the_white_mug_on_the_left_plate_and_put_the_yellow_and_white_mug_on_the_right_plate,
              LIVING_ROOM_SCENE6_put_the_white_mug_on_the_plate_and_put_the_chocolate_pudding_to_the_right_of_the_plate]
      episodes: 30
      labeled: 10
      size: 64
      render: lean
stages:
  flow: {estimator: dis, preset: medium}
  train-tokenizer: {preset: tiny, steps: 1500}
  tokenize: {stride: 1}
  train-policy: {preset: tiny, steps: 1500}
  train-flow2action: {preset: tiny, steps: 1500, inputs: recon}
  train-bc: {preset: tiny, steps: 1500}
  evaluate: {env: libero, suite: libero_10, policies: [sof, bc], init_states: 10, size: 64, videos: 1, decoding: greedy}
