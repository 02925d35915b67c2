# A folder of ROS 1 / ROS 2 bags recorded on your robot.
#   sofdata run rosbag --set sources.0.paths=[/data/bags] --set sources.0.options.image_topic=/camera/color/image_raw
# Tutorial: docs/tutorials/ros-to-lerobot.md.
name: rosbag
description: flow and skill tokens from ROS recordings
store: data/rosbag.zarr
runs: runs/rosbag
sources:
  - kind: rosbag
    paths: [data/bags]
    options: {image_topic: /camera/image_raw, fps: 10}
    resize: 128x128
stages:
  flow: {estimator: auto, preset: medium}
  train-tokenizer: {preset: cpu, steps: 2400, precision: bf16}
  tokenize: {stride: 1}
