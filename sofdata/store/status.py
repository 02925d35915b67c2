"""What a store holds, stage by stage: the `sofdata status STORE` rows (done / stale / missing)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from sofdata.store import layout
from sofdata.store.lineage import is_current
from sofdata.store.store import open_store


def store_status(path: str | Path) -> list[dict[str, Any]]:
    """Per product version: how many episodes hold it and whether those are current (``is_current``)."""
    st = open_store(path)
    eps = st.episodes()
    rows = [{"stage": "ingest", "state": "done" if eps else "missing",
             "ran_at": max((e.meta["committed_at"] for e in eps), default=None),
             "summary": {"episodes": len(eps), "frames": sum(e.num_frames for e in eps)}}]
    for kind in layout.PRODUCT_KINDS:
        versions = st.product_versions(kind)
        if not versions and kind != layout.PROXIES:  # proxies are optional: no row when there are none
            rows.append({"stage": kind, "state": "missing", "ran_at": None, "summary": {}})
        for v in versions:
            have, stale = 0, 0
            for e in eps:
                if not e.has_product(kind, v.name):
                    continue
                have += 1
                if not is_current(e, kind, v.name):
                    stale += 1
            state = "missing" if have == 0 else ("stale" if stale or have < len(eps) else "done")
            rows.append({"stage": f"{kind}:{v.name}", "state": state, "ran_at": v.record.get("created_at"),
                         "summary": {"episodes": f"{have}/{len(eps)}", "stale": stale}})
    st.save_index()  # the lineages read above: one stat each next time
    return rows
