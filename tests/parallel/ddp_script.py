"""Run under torchrun by test_ddp: a few tiny tokenizer steps, then each rank writes its weights' hash."""

import hashlib
import os
import sys

import torch

from sofdata.skills.model import preset
from sofdata.skills.train import train_tokenizer

store, out = sys.argv[1], sys.argv[2]
run = train_tokenizer(store, out, preset("tiny", horizon=16, batch=8), steps=6, seed=0, device="cpu")
h = hashlib.sha256()
for k, v in sorted(run.model.state_dict().items()):
    h.update(k.encode())
    h.update(v.detach().cpu().numpy().tobytes())
with open(os.path.join(out, f"rank{os.environ['RANK']}.sha"), "w") as f:
    f.write(h.hexdigest())
print(f"world {torch.distributed.get_world_size() if torch.distributed.is_initialized() else 1}", flush=True)  # one write: ranks share the pipe
