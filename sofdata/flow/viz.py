"""Flow pictures: the Middlebury-style colour wheel and arrow overlays (the paper's flow plans)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from sofdata.errors import ConfigError


def flow_to_color(flow: np.ndarray, max_magnitude: float | None = None) -> np.ndarray:
    """(H,W,2) flow -> (H,W,3) uint8 RGB: hue = direction, saturation = magnitude."""
    fx, fy = flow[..., 0].astype(np.float32), flow[..., 1].astype(np.float32)
    mag, ang = cv2.cartToPolar(fx, fy)
    top = max_magnitude if max_magnitude else max(float(np.percentile(mag, 99)), 1e-6)
    hsv = np.zeros((*flow.shape[:2], 3), np.uint8)
    hsv[..., 0] = (ang * 180 / np.pi / 2).astype(np.uint8)
    hsv[..., 1] = np.clip(mag / top * 255, 0, 255).astype(np.uint8)
    hsv[..., 2] = 255
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)


def draw_arrows(image: np.ndarray, flow: np.ndarray, step: int | None = None, scale: float = 1.0,
                color: tuple[int, int, int] = (255, 64, 0)) -> np.ndarray:
    """Arrows of ``flow`` (h,w,2, pixels of its own size) drawn on a copy of ``image`` (H,W,3)."""
    out = np.ascontiguousarray(image.copy())
    h, w = flow.shape[:2]
    sy, sx = image.shape[0] / h, image.shape[1] / w
    step = step or max(2, min(h, w) // 12)
    for y in range(step // 2, h, step):
        for x in range(step // 2, w, step):
            dx, dy = flow[y, x]
            p0 = (int((x + 0.5) * sx), int((y + 0.5) * sy))
            p1 = (int(p0[0] + dx * sx * scale), int(p0[1] + dy * sy * scale))
            if abs(p1[0] - p0[0]) + abs(p1[1] - p0[1]) >= 1:
                cv2.arrowedLine(out, p0, p1, color, 1, cv2.LINE_AA, tipLength=0.3)
    return out


def flow_plan(frame: np.ndarray, flows: np.ndarray, scale: float | None = None) -> np.ndarray:
    """First frame with the summed displacement of a flow segment (S,h,w,2) drawn as arrows.

    ``scale=None`` stretches arrows so the largest (99th percentile) spans most of the arrow
    grid spacing: robot flow plans are often a pixel or two, invisible at true length.
    """
    total = flows.sum(0)
    if scale is None:
        h, w = total.shape[:2]
        step = max(2, min(h, w) // 12) * frame.shape[0] / h  # grid spacing in display pixels
        mag = np.percentile(np.linalg.norm(total, axis=-1), 99) * frame.shape[0] / h
        scale = 0.9 * step / mag if mag > 1e-6 else 1.0
    return draw_arrows(frame, total, scale=scale, color=(255, 230, 0))


def panel(frame: np.ndarray, flow: np.ndarray, size: int = 256) -> np.ndarray:
    """[frame | colour wheel | arrows] side by side, each ``size`` pixels high."""
    def up(img: np.ndarray) -> np.ndarray:
        w = int(round(img.shape[1] * size / img.shape[0]))
        return cv2.resize(img, (w, size), interpolation=cv2.INTER_NEAREST)

    big = up(frame)
    return np.concatenate([big, up(flow_to_color(flow)), draw_arrows(big, flow)], 1)


def write_episode_viz(frames: np.ndarray, flows: np.ndarray, index: np.ndarray, out: Path, fps: float = 10) -> Path:
    """A PNG (middle flow field) or an mp4/gif (every field) of an episode's flow."""
    out = Path(out)
    suffix = out.suffix.lower()
    out.parent.mkdir(parents=True, exist_ok=True)
    if suffix == ".png":
        i = len(flows) // 2
        img = panel(frames[index[i, 0]], flows[i])
        cv2.imwrite(str(out), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
        return out
    if suffix in (".mp4", ".gif"):
        from sofdata.media.video import write_video

        write_video(out, [panel(frames[a], f) for (a, _), f in zip(index, flows)], fps=fps)
        return out
    raise ConfigError(f"--out {out}: expected a .png, .mp4 or .gif file")
