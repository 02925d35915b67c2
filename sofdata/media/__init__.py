"""Writing pictures and videos (mp4 / gif) of frames, flow and rollouts."""
