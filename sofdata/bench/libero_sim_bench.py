"""`sofdata bench libero-sim`: where a LIBERO step and frame spend their time, baseline vs fast path.

One environment, one run: the setup (scene build, first and later resets), a control step through
robosuite's ``env.step`` vs ``LiberoTask.step`` (split into physics, controller forward passes and the
rest), a 64x64 frame under each render quality (and the levers one by one, with their pixel
difference to the official image), and one scripted episode generated each way (state-only
simulation + rendering of the stored frames; the median of ``rounds`` interleaved runs). Times are medians over interleaved rounds; CPU
seconds are the process's (Mesa's render threads included), wall seconds beside them.
"""

from __future__ import annotations

import copy
import os
import statistics
import time
from dataclasses import dataclass, field

import numpy as np


@dataclass
class LiberoSimBench:
    task: str
    size: int
    setup_s: dict[str, float]
    step_ms: dict[str, float]  # CPU ms per control step: robosuite / fast; physics / forward / rest
    render_ms: dict[str, float]  # CPU ms per frame by variant
    render_wall_ms: dict[str, float]
    faces: dict[str, int]
    pixel_diff: dict[str, float]  # mean |difference| (0..255) to the official image, same state
    episode: dict[str, dict[str, float]] = field(default_factory=dict)  # path -> steps, sim_s, render_s, total_s

    def as_dict(self) -> dict:
        base, fast = self.episode.get("baseline", {}), self.episode.get("fast", {})
        return {"task": self.task, "size": self.size, "setup_s": self.setup_s, "step_ms": self.step_ms,
                "render_ms": self.render_ms, "render_wall_ms": self.render_wall_ms, "faces": self.faces,
                "pixel_diff_vs_official": self.pixel_diff, "episode": self.episode,
                "render_speedup": _ratio(self.render_ms.get("official"), self.render_ms.get("lean")),
                "render_speedup_vs_fast": _ratio(self.render_ms.get("fast"), self.render_ms.get("lean")),
                "step_speedup": _ratio(self.step_ms.get("robosuite"), self.step_ms.get("fast")),
                "episode_speedup": _ratio(base.get("total_s"), fast.get("total_s")),
                "episode_speedup_vs_fast_before": _ratio(self.episode.get("fast_before", {}).get("total_s"),
                                                         fast.get("total_s")),
                "episode_speedup_vs_lean_no_cull": _ratio(self.episode.get("lean_no_cull", {}).get("total_s"),
                                                          fast.get("total_s")),
                "llvmpipe_threads": os.environ.get("LP_NUM_THREADS")}


def _ratio(a: float | None, b: float | None) -> float | None:
    return round(a / b, 3) if a and b else None


# Render variants: (quality preset, overrides) -- the presets and the levers one at a time.
VARIANTS = {
    "official": ("official", {}),
    "fast": ("fast", {}),
    "fast+buffer": ("fast", {"buffer": True}),
    "fast+meshes": ("fast", {"mesh": True}),
    "lean": ("lean", {}),
    "lean-no-cull": ("lean", {"cull": False}),
    "fast+buffer+meshes": ("fast", {"buffer": True, "mesh": True}),
    "lean-no-aa": ("lean", {"supersample": 1}),
    "lean-msaa": ("lean", {"supersample": 1, "samples": 4}),
}


def _options(variant: str, size: int):
    from dataclasses import replace

    from sofdata.sim.libero_render import LEAN_CELL_METRES_PX, RenderOptions

    quality, over = VARIANTS[variant]
    opts = RenderOptions.of(quality, size)
    if over.get("buffer"):
        opts = replace(opts, buffer=size)
    if over.get("mesh"):
        opts = replace(opts, mesh_cell=LEAN_CELL_METRES_PX / size)
    if "supersample" in over:
        opts = replace(opts, supersample=over["supersample"], buffer=size)
    if "samples" in over:
        opts = replace(opts, samples=over["samples"])
    if "cull" in over:
        opts = replace(opts, cull=over["cull"])
    return opts


def _timed(fn, n: int) -> tuple[float, float]:
    """(CPU s, wall s) per call over n calls."""
    c0, w0 = time.process_time(), time.perf_counter()
    for _ in range(n):
        fn()
    return (time.process_time() - c0) / n, (time.perf_counter() - w0) / n


def bench_libero_sim(task: str = "put_the_bowl_on_the_stove", suite: str = "libero_goal", size: int = 64,
                     frames: int = 20, steps: int = 20, rounds: int = 3, episode: bool = True,
                     assets=None, on_progress=None) -> LiberoSimBench:
    import mujoco

    from sofdata.sim.libero_env import LiberoTask
    from sofdata.sim.libero_scripted import simulate_scripted

    say = on_progress or (lambda *_: None)
    t0 = time.perf_counter()
    env = LiberoTask(suite, task, size=size, assets=assets, quality="official")
    setup = {"build": time.perf_counter() - t0}
    t0 = time.perf_counter()
    env.reset(init_index=0)
    setup["first_reset"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    env.reset(init_index=1)
    setup["reset"] = time.perf_counter() - t0
    say(f"scene built in {setup['build']:.1f} s, first reset {setup['first_reset']:.1f} s, later resets "
        f"{setup['reset'] * 1e3:.0f} ms")
    try:
        # Control steps: both loops from the same state, interleaved rounds.
        rng = np.random.default_rng(0)
        acts = rng.uniform(-0.3, 0.3, (steps, 7))
        step_runs: dict[str, list[float]] = {"robosuite": [], "fast_full_forward": [], "fast_robosuite_update": [],
                                             "fast": []}
        for _ in range(rounds):
            for name, fn, lean, upd in (("robosuite", env.robosuite_step, False, False),
                                        ("fast_full_forward", env.step, False, False),
                                        ("fast_robosuite_update", env.step, True, False), ("fast", env.step, True, True)):
                env.reset(init_index=0)
                env.lean_forward, env.fast_update = lean, upd
                it = iter(acts)
                step_runs[name].append(_timed(lambda fn=fn, it=it: fn(next(it)), steps)[0])
        env.lean_forward, env.fast_update = True, True
        # Physics alone: the same number of mj_step (and one controller mj_forward each) on a copy.
        m, d = env.raw.sim.model._model, copy.copy(env.raw.sim.data._data)
        sub = env._substeps
        phys = min(_timed(lambda: [mujoco.mj_step(m, d) for _ in range(sub)], 5)[0] for _ in range(rounds))
        fwd = min(_timed(lambda: [mujoco.mj_forward(m, d) for _ in range(sub)], 5)[0] for _ in range(rounds))
        from sofdata.sim.libero_env import _ControllerSim

        lean = _ControllerSim(env.raw.sim)
        lean._d = d
        lean_fwd = min(_timed(lambda: [lean.forward() for _ in range(sub)], 5)[0] for _ in range(rounds))
        step_ms = {k: statistics.median(v) * 1e3 for k, v in step_runs.items()}
        step_ms.update({"physics_mj_step": phys * 1e3, "controller_forward_full": fwd * 1e3,
                        "controller_forward": lean_fwd * 1e3,
                        "python_and_rest": step_ms["fast"] - (phys + lean_fwd) * 1e3})
        say(f"control step: robosuite {step_ms['robosuite']:.1f} ms, fast with the controller's full forward "
            f"{step_ms['fast_full_forward']:.1f} ms, with robosuite's controller update "
            f"{step_ms['fast_robosuite_update']:.1f} ms, fast {step_ms['fast']:.1f} ms (physics {phys * 1e3:.1f}, "
            f"controller forward {lean_fwd * 1e3:.1f} (full: {fwd * 1e3:.1f}), Python and the rest "
            f"{step_ms['python_and_rest']:.1f})")

        # Frames: every variant renders the same state.
        env.reset(init_index=0)
        settings = env._render_settings
        ref = None
        cpu: dict[str, list[float]] = {v: [] for v in VARIANTS}
        wall: dict[str, list[float]] = {v: [] for v in VARIANTS}
        faces, diff = {}, {}
        for _ in range(rounds):
            for v in VARIANTS:
                env.render_options = _options(v, size)
                img = env.render().astype(np.int16)  # applies the options (rebuilds once) outside the timing
                if v == "official" and ref is None:
                    ref = img
                diff[v] = float(np.abs(img - ref).mean())
                faces[v] = settings.faces
                c, w = _timed(env.render_raw, frames)
                cpu[v].append(c)
                wall[v].append(w)
        render_ms = {v: statistics.median(x) * 1e3 for v, x in cpu.items()}
        render_wall = {v: statistics.median(x) * 1e3 for v, x in wall.items()}
        for v in VARIANTS:
            say(f"  {v:<14} {render_ms[v]:6.1f} ms CPU ({render_wall[v]:6.1f} wall) a {size}x{size} frame, "
                f"{faces[v]:>6} mesh triangles, mean |diff| to official {diff[v]:.2f}")
        result = LiberoSimBench(task, size, setup, step_ms, render_ms, render_wall, faces, diff)

        if episode:  # one scripted episode, generated as the source does: simulate, then render its frames
            # baseline: robosuite's step, the official render; fast_before: our step with the controller's
            # full forward, lean frames set through set_state; lean_no_cull: the lean forward, robosuite's
            # controller update, show_state, lean frames drawn whole (the fast path until 2026-12-22 noon);
            # fast: the lean forward, the OSC update of _osc_update, lean frames with view culling.
            from dataclasses import replace

            paths = (("baseline", "official", env.robosuite_step, False, False, False, env.set_state),
                     ("fast_before", "lean", None, False, False, False, env.set_state),
                     ("lean_no_cull", "lean", None, True, False, False, env.show_state),
                     ("fast", "lean", None, True, True, True, env.show_state))
            runs: dict[str, list[dict]] = {p[0]: [] for p in paths}
            for _ in range(rounds):  # interleaved rounds, the median episode of each path is reported
                for path, quality, stepper, lean_fwd, fast_update, cull, show in paths:
                    env.render_options = replace(_options(quality, size), cull=cull)
                    env.render()
                    env.lean_forward, env.fast_update = lean_fwd, fast_update
                    if stepper is not None:
                        env.step = stepper  # the instance attribute shadows the method for this run
                    c0 = time.process_time()
                    ep = simulate_scripted(env, seed=0)
                    sim_s = time.process_time() - c0
                    if stepper is not None:
                        del env.step
                    env.lean_forward, env.fast_update = True, True
                    c0 = time.process_time()
                    for s in ep.states[:-1]:
                        show(s)
                        env.render_raw()
                    render_s = time.process_time() - c0
                    runs[path].append({"steps": len(ep.actions), "success": bool(ep.success), "sim_s": sim_s,
                                       "render_s": render_s, "total_s": sim_s + render_s})
            for path, quality, *_ in paths:
                med = sorted(runs[path], key=lambda r: r["total_s"])[(len(runs[path]) - 1) // 2]
                result.episode[path] = {**med, "total_s_runs": [r["total_s"] for r in runs[path]]}
                say(f"scripted episode, {path} ({quality}): {med['steps']} steps, success {med['success']}, "
                    f"state-only {med['sim_s']:.2f} s + rendering {med['render_s']:.2f} s = {med['total_s']:.2f} s CPU "
                    f"(median of {len(runs[path])})")
            env.render_options = _options("lean", size)
        return result
    finally:
        env.close()
