"""What the store viewer shows, rendered from the store through its read API, one URL path at a time.

The page (``page.py``) asks for these paths; the local server answers each on
demand, and ``--out`` writes every one of them as a file, so both modes serve
the same bytes::

    index.html                              the page (inline CSS and JS, nothing from the network)
    data/index.js                           store summary: episodes, sources, products
    data/ep/<id>.js                         one episode: timestamps, actions, flow and skill timelines
    img/wheel.png                           the colour-wheel legend
    img/<id>/frame/<t>.jpg                  frame t
    img/<id>/flow/<version>/color/<j>.jpg   flow field j as a colour wheel
    img/<id>/flow/<version>/arrows/<j>.jpg  flow field j as arrows on its first frame
    img/<id>/plan/<version>/<s>.jpg         skill segment s: its decoded flow plan on its first frame

Data documents are JavaScript (``SOF_DATA(name, {...})``) rather than JSON so
that the static copy also works from ``file://``, where browsers refuse fetches.
"""

from __future__ import annotations

import json
import logging
import re
from collections.abc import Iterator
from functools import lru_cache
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from sofdata.errors import ProductError, SofdataError
from sofdata.flow.viz import draw_arrows, flow_plan, flow_to_color
from sofdata.store import Episode, Store, layout

log = logging.getLogger(__name__)

PANEL_PX = 256  # rendered height of flow panels and plans (small frames are upscaled to it)
_ROUTE = re.compile(
    r"^img/(?P<id>[^/]+)/(?:frame/(?P<t>\d+)|flow/(?P<fv>[^/]+)/(?P<how>color|arrows)/(?P<j>\d+)"
    r"|plan/(?P<sv>[^/]+)/(?P<s>\d+))\.jpg$")


class NotFound(SofdataError):
    """A viewer path that names nothing in the store."""


def _jpeg(rgb: np.ndarray, quality: int = 90) -> bytes:
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR),
                           [cv2.IMWRITE_JPEG_QUALITY, quality])
    assert ok
    return buf.tobytes()


def _upscale(img: np.ndarray, height: int = PANEL_PX) -> np.ndarray:
    if img.shape[0] >= height:
        return img
    w = round(img.shape[1] * height / img.shape[0])
    return cv2.resize(img, (w, height), interpolation=cv2.INTER_NEAREST)


def _rounded(a: np.ndarray, digits: int = 5) -> list:
    return np.round(np.asarray(a, np.float64), digits).tolist()


def _code_key(codes: np.ndarray) -> str:
    return "-".join(str(int(c)) for c in codes)


def data_js(name: str, doc: Any) -> bytes:
    return f"SOF_DATA({json.dumps(name)}, {json.dumps(doc, allow_nan=False)});\n".encode()


class StoreRenderer:
    """Answers viewer paths from a store; reads only what the asked path shows."""

    def __init__(self, store: Store, episodes: list[str] | None = None) -> None:
        self.store = store
        self.ids = [e.id for e in store.episodes(episodes)]
        self._allowed = set(self.ids)
        self._tokenizers: dict[str, Any] = {}
        self._flow_scale = lru_cache(maxsize=256)(self._compute_flow_scale)

    # documents ------------------------------------------------------------
    def index(self) -> dict[str, Any]:
        summary = self.store.summary()
        eps = [e for e in summary["episodes"] if e["id"] in self._allowed]
        return {"store": self.store.root.name, "path": str(self.store.root), "episodes": eps,
                "products": {k: [v["name"] for v in vs] for k, vs in summary["products"].items()}}

    def episode_doc(self, ep: Episode) -> dict[str, Any]:
        actions = ep.actions()
        doc: dict[str, Any] = {
            "id": ep.id, "source": ep.source, "language": ep.language, "task": ep.task, "fps": ep.fps,
            "num_frames": ep.num_frames, "height": ep.height, "width": ep.width,
            "timestamps": _rounded(ep.timestamps(), 4),
            "actions": None if actions is None else _rounded(actions), "flows": {}, "skills": {}}
        for v in ep.product_names(layout.FLOW):
            index = ep.flow_index(v)
            field_of = np.full(ep.num_frames, -1, np.int64)
            for j in range(len(index) - 1, -1, -1):
                field_of[index[j, 0]] = j
            doc["flows"][v] = {"fields": len(index), "field_of_frame": field_of.tolist(),
                               "pairs": index.tolist()}
        for v in ep.product_names(layout.SKILLS):
            doc["skills"][v] = self._skill_doc(ep, v)
        return doc

    def _skill_doc(self, ep: Episode, version: str) -> dict[str, Any]:
        codes, starts = ep.skills(version)
        record = self.store.product_version(layout.SKILLS, version).record
        index = ep.flow_index(record.get("flow"))
        frames = index[np.minimum(starts, len(index) - 1), 0]
        horizon = int(record.get("horizon") or 1)
        ends = index[np.minimum(starts + horizon - 1, len(index) - 1), 1]
        segs = [{"start": int(f), "end": int(e), "codes": c.astype(int).tolist(), "key": _code_key(c)}
                for f, e, c in zip(frames, ends, codes)]
        return {"horizon": horizon, "flow": record.get("flow"), "vocab_size": record.get("vocab_size"),
                "decoder": "tokenizer" if self._tokenizer(version) is not None else "stored flow",
                "segments": segs}

    # images ---------------------------------------------------------------
    def frame(self, ep: Episode, t: int) -> bytes:
        if not 0 <= t < ep.num_frames:
            raise NotFound(f"episode {ep.id} has no frame {t}")
        return _jpeg(ep.frames(t, t + 1)[0])

    def _compute_flow_scale(self, eid: str, version: str) -> float:
        """The episode's 99th-percentile flow magnitude: one colour and arrow scale for all its fields."""
        ep = self.store.episode(eid)
        tops = [1e-6]
        n = len(ep.flow_index(version))
        for s in range(0, n, 64):
            tops.append(float(np.percentile(np.linalg.norm(ep.flow(version, s, s + 64), axis=-1), 99)))
        return max(tops)

    def _field(self, ep: Episode, version: str, j: int) -> tuple[np.ndarray, int]:
        index = ep.flow_index(version)
        if not 0 <= j < len(index):
            raise NotFound(f"episode {ep.id} has no flow field {j} in version {version!r}")
        return ep.flow(version, j, j + 1)[0], int(index[j, 0])

    def flow_image(self, ep: Episode, version: str, j: int, how: str) -> bytes:
        field, a = self._field(ep, version, j)
        scale = self._flow_scale(ep.id, version)
        if how == "color":  # stretched to the frame's aspect, so it lines up with the frame beside it
            color = flow_to_color(field, max_magnitude=scale)
            size = (round(PANEL_PX * ep.width / ep.height), PANEL_PX)
            return _jpeg(cv2.resize(color, size, interpolation=cv2.INTER_LINEAR))
        big = _upscale(ep.frames(a, a + 1)[0])
        h, w = field.shape[:2]
        step = max(2, min(h, w) // 12) * big.shape[0] / h
        gain = 0.9 * step / (scale * big.shape[0] / h)  # the episode's largest motion spans one grid cell
        return _jpeg(draw_arrows(big, field, scale=max(gain, 1.0), color=(255, 80, 40)))

    def _tokenizer(self, version: str) -> Any:
        """The skill version's tokenizer when its checkpoint is still there and unchanged, else None."""
        if version in self._tokenizers:
            return self._tokenizers[version]
        model = None
        record = self.store.product_version(layout.SKILLS, version).record
        path = record.get("tokenizer")
        if path and Path(path).exists():
            try:
                from sofdata.skills.train import load_tokenizer
                from sofdata.train.runs import checkpoint_hash

                if checkpoint_hash(Path(path)) == record.get("tokenizer_sha256"):
                    model = load_tokenizer(Path(path), "cpu")[0]
            except (SofdataError, OSError, RuntimeError, KeyError, ValueError) as err:
                log.warning("skills %s: cannot load tokenizer %s (%s); plans show the stored flow", version,
                            path, err)
        self._tokenizers[version] = model
        return model

    def plan(self, ep: Episode, version: str, s: int) -> bytes:
        """Segment s's flow plan drawn on its first frame: decoded from its codes by the tokenizer when it
        is available, else the stored flow of the segment (what the codes were computed from)."""
        codes, starts = ep.skills(version)
        if not 0 <= s < len(starts):
            raise NotFound(f"episode {ep.id} has no skill segment {s} in version {version!r}")
        record = self.store.product_version(layout.SKILLS, version).record
        flow_version = record.get("flow")
        index = ep.flow_index(flow_version)
        start = int(min(starts[s], len(index) - 1))
        horizon = int(record.get("horizon") or 1)
        first = ep.frames(int(index[start, 0]), int(index[start, 0]) + 1)[0]
        model = self._tokenizer(version)
        if model is not None:
            from sofdata.skills.tokenize import decode_plan

            flows = decode_plan(model, codes[s : s + 1], first[None])[0]
        else:
            flows = ep.flow(flow_version, start, start + horizon)
        return _jpeg(flow_plan(_upscale(first, 192), flows))

    @staticmethod
    def wheel(size: int = 96) -> bytes:
        yy, xx = np.mgrid[0:size, 0:size].astype(np.float32) - (size - 1) / 2
        color = flow_to_color(np.stack([xx, yy], -1), max_magnitude=size / 2)
        color[np.hypot(xx, yy) > size / 2] = 255
        _ok, buf = cv2.imencode(".png", cv2.cvtColor(color, cv2.COLOR_RGB2BGR))
        return buf.tobytes()

    # routing --------------------------------------------------------------
    def _episode(self, eid: str) -> Episode:
        if eid not in self._allowed:
            raise NotFound(f"no episode {eid!r}")
        return self.store.episode(eid)

    def get(self, path: str) -> tuple[bytes, str]:
        """(body, content type) of a viewer path; NotFound for anything else."""
        from sofdata.view.page import page_html

        path = path.lstrip("/") or "index.html"
        if path == "index.html":
            return page_html().encode(), "text/html; charset=utf-8"
        if path == "data/index.js":
            return data_js("index", self.index()), "text/javascript"
        if path.startswith("data/ep/") and path.endswith(".js"):
            eid = path[len("data/ep/"):-3]
            return data_js(f"ep/{eid}", self.episode_doc(self._episode(eid))), "text/javascript"
        if path == "img/wheel.png":
            return self.wheel(), "image/png"
        m = _ROUTE.match(path)
        if not m:
            raise NotFound(f"no viewer path {path!r}")
        ep = self._episode(m["id"])
        try:
            if m["t"] is not None:
                return self.frame(ep, int(m["t"])), "image/jpeg"
            if m["fv"] is not None:
                if m["fv"] not in ep.product_names(layout.FLOW):
                    raise NotFound(f"episode {ep.id} has no flow version {m['fv']!r}")
                return self.flow_image(ep, m["fv"], int(m["j"]), m["how"]), "image/jpeg"
            if m["sv"] not in ep.product_names(layout.SKILLS):
                raise NotFound(f"episode {ep.id} has no skills version {m['sv']!r}")
            return self.plan(ep, m["sv"], int(m["s"])), "image/jpeg"
        except ProductError as err:
            raise NotFound(str(err)) from err

    def paths(self) -> Iterator[str]:
        """Every path the page can ask for (what ``--out`` writes)."""
        yield from ("index.html", "data/index.js", "img/wheel.png")
        for eid in self.ids:
            ep = self.store.episode(eid)
            yield f"data/ep/{eid}.js"
            for t in range(ep.num_frames):
                yield f"img/{eid}/frame/{t}.jpg"
            for v in ep.product_names(layout.FLOW):
                for j in range(len(ep.flow_index(v))):
                    yield f"img/{eid}/flow/{v}/color/{j}.jpg"
                    yield f"img/{eid}/flow/{v}/arrows/{j}.jpg"
            for v in ep.product_names(layout.SKILLS):
                for s in range(len(ep.skills(v)[1])):
                    yield f"img/{eid}/plan/{v}/{s}.jpg"
