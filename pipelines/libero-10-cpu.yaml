# LIBERO-10, the paper's long-horizon setting, at a CPU-feasible scale (extra sofdata[libero]): its 4 tasks of
# LIBERO-10 (two stages each), scripted demonstrations made here (sofdata.sim.libero_scripted's sequenced plans,
# written as LIBERO-layout HDF5 files, then read like downloaded ones), 64x64 agentview frames rendered lean,
# tiny presets; evaluation from the suite's first 10 init states per task (LIBERO's check_success, 520 steps).
# The paper's rows: SOF and BC with 10 labeled demos per task come out of this run (sources.0: 10 labeled of
# `episodes` per task, the rest action-free); BC with 30 labeled demos is the BC row of a second run with
# 30 labeled episodes per task on its own store:
#   sofdata run libero-10-cpu --set sources.0.options.episodes=30 --set sources.0.options.labeled=30 \
#     --set sources.0.options.hdf5_dir=data/libero-10-cpu-bc30-hdf5 --set store=data/libero-10-cpu-bc30.zarr \
#     --set runs=runs/libero-10-cpu-bc30 --set "evaluate.policies=[bc]"
# (the paper, 50 action-free + 10 labeled per task: SOF 0.16, BC 0.03 with 10 demos, 0.07 with 30).
# Not yet measured here: see the issue-40 report for the scripted success of each task's plan.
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
