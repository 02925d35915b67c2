"""Stages 2-3 of SOF: the skill policy, Flow2Action, the BC baseline and their training."""
