"""What a LIBERO camera draws, and how much of it: the render qualities of ``LiberoTask``.

MuJoCo on a machine without a GPU renders in software (Mesa llvmpipe through EGL or OSMesa), where
the cost is the triangles, not the pixels: LIBERO-GOAL's scene draws ~240k visual triangles (the
black bowl alone 43k, the Panda's links ~200k) for a 64x64 image where one pixel covers about 1.3 cm
of the table. Measured here (``sofdata bench libero-sim``), the levers are:

- mirror reflections: MuJoCo draws a reflective scene twice (floor and table): off in ``fast``/``lean``;
- the offscreen framebuffer: robosuite allocates 640x480 with 4x multisampling and clears all of it
  for every frame; ``lean`` allocates the image's size (same pixels, same multisampling);
- visual meshes: ``lean`` simplifies the meshes that only draw (no collision geom uses them, so
  physics is untouched) by vertex clustering on a grid of ``cell`` metres, a fraction of a pixel's
  footprint on the table: every triangle keeps its own normals and texture coordinates, its corners
  move by less than ``cell``; triangles that collapse or repeat are dropped;
- shadows: LIBERO's lights cast none, so there is nothing to switch off;
- antialiasing: at 64 px it shows (edges turn to stairs without it), but llvmpipe's 4x multisampling
  doubles the frame's cost; ``lean`` draws without it at twice the side and averages each 2x2 block
  (supersampling: the same four samples a pixel, in integers, for a fraction of the cost, because
  the cost is the triangles and they are the same).

- view culling: a Panda link above the image or beside it still costs its triangles (llvmpipe clips
  them only after transforming and setting them up); ``lean`` leaves out of the scene each mesh geom
  whose bounding box lies wholly outside the camera's view volume at that frame. Such a geom gives no
  pixel (no reflections, no shadows in ``lean``), and the others are drawn in the same order, so the
  image is the same bit for bit (tested over an episode's frames);
- llvmpipe's worker threads: at 64 px the frame is a few tiles, and handing them to threads costs more
  CPU than it saves (12.4 -> 11.2 ms a frame with ``LP_NUM_THREADS=0``, the same pixels):
  ``libero_env`` sets it unless the user did.

``official`` is robosuite's renderer untouched (the datasets' images). Generator and bench render
through the same ``LiberoTask.render_raw``, so with the same quality they see the same image.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

RENDER_QUALITIES = ("official", "fast", "lean")
# Mesh simplification grid of ``lean`` in metres for a size-pixel image: 0.4 m / size is ~0.5 of the
# agentview camera's pixel footprint at the table (6 mm at 64 px, 3 mm at 128 px).
LEAN_CELL_METRES_PX = 0.4


@dataclass(frozen=True)
class RenderOptions:
    reflections: bool = True
    buffer: int | None = None  # offscreen framebuffer side in pixels (None: robosuite's 640x480)
    samples: int | None = None  # multisampling (None: the model's, 4 in LIBERO)
    mesh_cell: float = 0.0  # metres; 0: meshes as loaded
    supersample: int = 1  # draw at this many times the side, then average each block (integers)
    cull: bool = False  # leave out the mesh geoms wholly outside the camera's view (no pixel changes)

    @staticmethod
    def of(quality: str, size: int) -> RenderOptions:
        if quality == "official":
            return RenderOptions()
        if quality == "fast":
            return RenderOptions(reflections=False)
        if quality == "lean":
            return RenderOptions(reflections=False, buffer=2 * size, samples=0, mesh_cell=LEAN_CELL_METRES_PX / size,
                                 supersample=2, cull=True)
        raise ValueError(quality)


def render_only_meshes(model) -> list[int]:
    """Meshes that no colliding geom uses (drawing is all they do)."""
    import mujoco

    users: dict[int, list[int]] = {}
    for g in range(model.ngeom):
        if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH:
            users.setdefault(int(model.geom_dataid[g]), []).append(g)
    return sorted(i for i, geoms in users.items()
                  if not any(model.geom_contype[g] or model.geom_conaffinity[g] for g in geoms))


def cluster_faces(vert: np.ndarray, face: np.ndarray, cell: float) -> tuple[np.ndarray, np.ndarray]:
    """Vertex clustering: each vertex moves to the first vertex of its ``cell`` grid box; -> (kept face
    indices in their order, their new vertex triples). Degenerate and repeated triangles are dropped."""
    key = np.floor(vert / cell).astype(np.int64)
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    rep = first[inverse.reshape(-1)]
    new = rep[face]
    keep = np.flatnonzero((new[:, 0] != new[:, 1]) & (new[:, 1] != new[:, 2]) & (new[:, 0] != new[:, 2]))
    _, uniq = np.unique(np.sort(new[keep], axis=1), axis=0, return_index=True)
    keep = keep[np.sort(uniq)]
    return keep, new[keep]


class RenderSettings:
    """Applies RenderOptions to one robosuite MjSim's offscreen renderer (and can undo them)."""

    def __init__(self, sim) -> None:
        self.sim = sim
        m = sim.model._model
        self._faces = (m.mesh_face.copy(), m.mesh_facenormal.copy(), m.mesh_facetexcoord.copy(),
                       m.mesh_facenum.copy())
        self._samples0 = int(m.vis.quality.offsamples)
        self._buffer0 = (int(m.vis.global_.offwidth), int(m.vis.global_.offheight))
        self._meshes = render_only_meshes(m)
        self.applied: RenderOptions | None = None
        self._context = None
        self.faces = int(m.mesh_facenum[self._meshes].sum()) if self._meshes else 0
        self.faces0 = self.faces

    def _set_meshes(self, cell: float) -> None:
        m = self.sim.model._model
        face, fnormal, ftex, fnum = self._faces
        total = 0
        for i in self._meshes:
            a, n = int(m.mesh_faceadr[i]), int(fnum[i])
            if cell > 0:
                va, vn = int(m.mesh_vertadr[i]), int(m.mesh_vertnum[i])
                keep, new = cluster_faces(m.mesh_vert[va:va + vn], face[a:a + n], cell)
                k = len(keep)
                m.mesh_face[a:a + k] = new
                m.mesh_facenormal[a:a + k] = fnormal[a + keep]
                m.mesh_facetexcoord[a:a + k] = ftex[a + keep]
                m.mesh_facenum[i] = k
            else:
                m.mesh_face[a:a + n], m.mesh_facenormal[a:a + n] = face[a:a + n], fnormal[a:a + n]
                m.mesh_facetexcoord[a:a + n], m.mesh_facenum[i] = ftex[a:a + n], n
                k = n
            total += k
        self.faces = total

    def apply(self, opts: RenderOptions) -> None:
        """Set the options on the current render context (created by robosuite at reset); a new
        context (robosuite rebuilt its renderer) gets them again. Mesh and buffer changes rebuild the
        MuJoCo render context (uploads meshes, allocates the framebuffer): ~0.1-1 s, once."""
        import mujoco

        ctx = self.sim._render_context_offscreen
        if ctx is None or (opts == self.applied and ctx is self._context):
            return
        m = self.sim.model._model
        rebuild = ctx is not self._context or self.applied is None or (
            (opts.mesh_cell, opts.buffer, opts.samples) != (self.applied.mesh_cell, self.applied.buffer,
                                                            self.applied.samples))
        if rebuild:
            self._set_meshes(opts.mesh_cell)
            m.vis.quality.offsamples = self._samples0 if opts.samples is None else opts.samples
            w, h = (opts.buffer, opts.buffer) if opts.buffer else self._buffer0
            m.vis.global_.offwidth, m.vis.global_.offheight = w, h
            ctx.gl_ctx.make_current()
            ctx.con.free()
            ctx._set_mujoco_context_and_buffers()
        ctx.scn.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = int(opts.reflections)
        self.applied, self._context = opts, ctx


class ViewCull:
    """Which drawable mesh geoms lie wholly outside a fixed camera's view volume (``hidden``), and a scene
    update without them (``update_scene``): the geoms move to a group the scene option does not draw
    for the update and go back at once, so the model is left as it was."""

    def __init__(self, model, vopt, margin: float = 0.01) -> None:
        import mujoco

        self.model, self.margin = model, margin
        drawn = [g for g in range(model.ngeom) if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH
                 and 0 <= model.geom_group[g] < len(vopt.geomgroup) and vopt.geomgroup[model.geom_group[g]]]
        self.geoms = np.asarray(drawn, dtype=np.int64)
        off = [i for i in range(len(vopt.geomgroup)) if not vopt.geomgroup[i]]
        self.off_group = off[0] if off else None
        # a geom out of view can still show in a mirror or cast a shadow into it
        self.usable = self.off_group is not None and len(self.geoms) > 0 and not (
            model.nlight and np.any(model.light_castshadow))
        self.static_hidden = np.zeros(0, dtype=np.int64)  # set by find_static_hidden
        self._poses: tuple[np.ndarray, ...] | None = None  # the model poses it was found for
        corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=np.float64)
        if len(self.geoms):
            aabb = model.geom_aabb[self.geoms]  # centre (3) and half sizes (3) in the geom's frame
            self._local = aabb[:, None, :3] + corners[None] * aabb[:, None, 3:]  # (G,8,3)
        else:
            self._local = np.zeros((0, 8, 3))

    def hidden(self, data, camera_id: int, aspect: float) -> np.ndarray:
        """Geoms (ids) whose 8 box corners are all beyond one plane of the view volume."""
        m = self.model
        if not len(self.geoms):
            return self.geoms
        rot = data.geom_xmat[self.geoms].reshape(-1, 3, 3)
        world = np.einsum("gij,gkj->gki", rot, self._local) + data.geom_xpos[self.geoms][:, None]
        cam_pos, cam_rot = data.cam_xpos[camera_id], data.cam_xmat[camera_id].reshape(3, 3)
        p = (world - cam_pos) @ cam_rot  # camera frame: x right, y up, looking along -z
        depth = -p[..., 2]
        ty = np.tan(np.deg2rad(m.cam_fovy[camera_id]) / 2)
        tx = ty * aspect
        mg = self.margin
        near, far = m.vis.map.znear * m.stat.extent, m.vis.map.zfar * m.stat.extent
        out = ((depth < near - mg).all(1) | (depth > far + mg).all(1)
               | (p[..., 0] > tx * depth + mg).all(1) | (p[..., 0] < -tx * depth - mg).all(1)
               | (p[..., 1] > ty * depth + mg).all(1) | (p[..., 1] < -ty * depth - mg).all(1))
        return self.geoms[out]

    def find_static_hidden(self, ctx, data, camera_id: int, viewport) -> np.ndarray:
        """Opaque geoms fixed to the world (no joint up their chain) that give no pixel when only such
        geoms are drawn: hidden behind fixed opaque geoms or out of view for good, since what moves
        can only cover more (the Panda's pedestal under the table: a quarter of LIBERO's triangles).
        Found from a segmentation render of those geoms at the image's own resolution."""
        import mujoco

        m = self.model
        self.static_hidden = np.zeros(0, dtype=np.int64)
        self._poses = self._fixed_poses()
        if not self.usable:
            return self.static_hidden
        body = m.geom_bodyid
        fixed = (m.body_weldid[body] == 0) & (m.body_mocapid[m.body_rootid[body]] < 0)  # mocap bodies move too
        drawn = np.array([0 <= gr < len(ctx.vopt.geomgroup) and bool(ctx.vopt.geomgroup[gr]) for gr in m.geom_group])
        scn = ctx.scn

        def update(hide: np.ndarray) -> list:
            groups = m.geom_group[hide].copy()
            m.geom_group[hide] = self.off_group
            try:
                mujoco.mjv_updateScene(m, data, ctx.vopt, ctx.pert, ctx.cam, mujoco.mjtCatBit.mjCAT_ALL, scn)
            finally:
                m.geom_group[hide] = groups
            return [scn.geoms[i] for i in range(scn.ngeom)]

        # a see-through geom neither hides what is behind it nor is left out (the wine rack: alpha 0.1)
        clear = [int(g.objid) for g in update(np.zeros(0, dtype=np.int64))
                 if g.objtype == mujoco.mjtObj.mjOBJ_GEOM and g.rgba[3] < 1.0]
        geoms = update(np.union1d(np.flatnonzero(drawn & ~fixed), np.asarray(clear, dtype=np.int64)))
        seg = np.empty((viewport.height, viewport.width, 3), dtype=np.uint8)
        scn.flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = 1
        scn.flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = 1
        try:
            mujoco.mjr_render(viewport, scn, ctx.con)
            mujoco.mjr_readPixels(seg, None, viewport, ctx.con)
        finally:
            scn.flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = 0
            scn.flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = 0
        ids = seg[..., 0].astype(np.int64) + (seg[..., 1].astype(np.int64) << 8) + (seg[..., 2].astype(np.int64) << 16)
        seen = set(np.unique(ids).tolist())  # segid + 1 per pixel, 0 where nothing is drawn
        shown = {int(g.objid) for g in geoms if g.objtype == mujoco.mjtObj.mjOBJ_GEOM and g.segid + 1 in seen}
        candidates = {int(g.objid) for g in geoms if g.objtype == mujoco.mjtObj.mjOBJ_GEOM}
        hidden = np.array(sorted(candidates - shown), dtype=np.int64)
        self.static_hidden = hidden[np.isin(hidden, self.geoms)]  # meshes only (the rest costs little)
        return self.static_hidden

    def _fixed_poses(self) -> tuple[np.ndarray, ...]:
        m = self.model
        return (m.body_pos.copy(), m.body_quat.copy(), m.geom_pos.copy(), m.geom_quat.copy(), m.cam_pos.copy(),
                m.cam_quat.copy())

    def same_fixed_poses(self) -> bool:
        """Whether the model's body, geom and camera poses are those ``static_hidden`` was found for (LIBERO's
        reset moves the fixtures by changing them)."""
        now = self._fixed_poses()
        return self._poses is not None and all(np.array_equal(a, b) for a, b in zip(self._poses, now))

    def update_scene(self, ctx, data, camera_id: int, aspect: float) -> int:
        """``mjv_updateScene`` of robosuite's render context without the hidden geoms; -> how many."""
        import mujoco

        m = self.model
        hide = np.union1d(self.hidden(data, camera_id, aspect), self.static_hidden) if self.usable else self.geoms[:0]
        groups = m.geom_group[hide].copy()
        m.geom_group[hide] = self.off_group if len(hide) else groups
        try:
            mujoco.mjv_updateScene(m, data, ctx.vopt, ctx.pert, ctx.cam, mujoco.mjtCatBit.mjCAT_ALL, ctx.scn)
        finally:
            m.geom_group[hide] = groups
        return len(hide)


def box_downsample(img: np.ndarray, factor: int) -> np.ndarray:
    """Average each ``factor`` x ``factor`` block of a uint8 (H,W,C) image, rounded half up, in integers."""
    if factor == 1:
        return img
    h, w, c = img.shape
    blocks = img.reshape(h // factor, factor, w // factor, factor, c).astype(np.uint32).sum((1, 3))
    n = factor * factor
    return ((blocks + n // 2) // n).astype(np.uint8)
