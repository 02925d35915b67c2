"""Training machinery shared by every trainer: the loop, run folders and checkpoints, presets, DDP, the stage tail."""
