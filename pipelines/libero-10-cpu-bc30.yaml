# The third row of the paper's LIBERO-10 table: BC with 30 labeled demos per task, on the episodes of
# pipelines/libero-10-cpu.yaml (the same hdf5_dir: the generator's files do not depend on `labeled`, so
# whichever of the two runs first makes them and the other reads them). Its own store, since an
# episode's labels are part of the store; the same init states, so its rollouts pair with the SOF and
# BC-10 rollouts of libero-10-cpu.
#   sofdata run libero-10-cpu-bc30
# Results and notes: docs/results/libero.md.
name: libero-10-cpu-bc30
description: BC with 30 labeled demos per task on the paper's 4 LIBERO-10 tasks at CPU scale
store: data/libero-10-cpu-bc30.zarr
runs: runs/libero-10-cpu-bc30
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
      labeled: 30
      size: 64
      render: lean
stages:
  train-bc: {preset: tiny, steps: 1500}
  evaluate: {env: libero, suite: libero_10, policies: [bc], init_states: 10, size: 64, videos: 1, decoding: greedy}
