"""Writes the numpy 1.x pickles in this folder (run with numpy 1.26, e.g. `python make.py`).

They pin the numpy 1.x module spellings (``numpy.core.*``) the restricted unpickler must accept;
numpy 2 writes ``numpy._core.*``. Content: see EXPECTED in tests/sources/test_safe_pickle.py.
"""

import collections
import pickle
from pathlib import Path

import numpy as np

here = Path(__file__).parent
obs = {"full_state": np.arange(42, dtype=np.float64).reshape(6, 7), "time_stamp": 1000.0 + 0.2 * np.arange(6)}
scalars = {"traj_ok": True, "vals": [np.float32(1.5), np.int64(3), np.bool_(True), np.str_("x")]}
robomimic = collections.OrderedDict([("agentview_image", np.arange(24, dtype=np.uint8).reshape(2, 2, 2, 3)),
                                     ("flag", np.bool_(False))])
for proto in (2, 4, 5):
    (here / f"obs_dict_p{proto}.pkl").write_bytes(pickle.dumps(obs, protocol=proto))
(here / "scalars_p4.pkl").write_bytes(pickle.dumps(scalars, protocol=4))
(here / "robomimic_p2.pkl").write_bytes(pickle.dumps(robomimic, protocol=2))
arr = np.empty(1, dtype=object)
arr[0] = {"observations": [{"images0": np.full((2, 2, 3), 7, np.uint8)}], "language": ["x"]}
np.save(here / "out.npy", arr, allow_pickle=True)
print(np.__version__, sorted(p.name for p in here.iterdir()))
