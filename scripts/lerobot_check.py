"""Issue 41's check with the real LeRobot: export each store kind, open / doctor / train with LeRobot's tools.

    .venv/bin/python scripts/lerobot_check.py [--venv ~/.cache/sofdata/lerobot-0.6.1-venv] [--out /tmp/lerobot-check]
                                              [--only mw-plain,bridge,...] [--diffusion] [--json report.json]

Creates the Python 3.12 venv with lerobot[dataset,training]==0.6.1 on first use (about 2 GB, outside the
repository). Prints one block per case and exits 1 when anything falls short (see sofdata/export/lerobot_compat.py).
"""

import argparse
import json
import sys
from dataclasses import asdict
from pathlib import Path

from sofdata.export.lerobot_compat import DEFAULT_VENV, run


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--venv", type=Path, default=DEFAULT_VENV)
    ap.add_argument("--out", type=Path, default=Path("/tmp/lerobot-check"))
    ap.add_argument("--only", default="", help="comma-separated case names (default: all)")
    ap.add_argument("--diffusion", action="store_true", help="also lerobot-train --policy.type=diffusion")
    ap.add_argument("--json", type=Path, default=None, help="write the full results here")
    a = ap.parse_args()
    only = {x for x in a.only.split(",") if x} or None
    results, bad = run(a.out, a.venv, only, a.diffusion)
    for r in results:
        print(f"== {r.case} ({r.seconds:.0f} s)\n   {r.export.splitlines()[0] if r.export else ''}")
        for name, d in r.datasets.items():
            p, doc = d["probe"], d["doctor"]
            line = (f"   {name}: {d['episodes']} episodes, {d['frames']} frames, robot_type {d['robot_type']}; "
                    f"LeRobotDataset: {'error' if 'error' in p else str(sum(p['decoded'].values())) + ' frames decoded, '}"
                    f"{'' if 'error' in p else str(p['nan_values']) + ' NaN, subset ' + str(p.get('subset'))}; "
                    f"doctor {doc.get('summary')}")
            for key in ("train_act", "train_diffusion"):
                if key in d:
                    line += f"; {key} {'ok' if d[key]['finished'] else 'FAILED ' + d[key]['error']} ({d[key]['seconds']} s)"
            print(line)
        if r.round_trip:
            print(f"   round trip: {json.dumps(r.round_trip)}")
    if a.json:
        a.json.write_text(json.dumps([asdict(r) for r in results], indent=1))
    print("\n".join(["PROBLEMS:", *bad]) if bad else "all checks passed")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
