"""Which arm's episodes a training run learns from, what it records of them, and the checks at evaluate time.

An episode's embodiment is what its source records (``Episode.embodiment``: robot, action space and
dimension, control rate; multi-arm sources such as ``robosuite-sim``); an episode without one (MetaWorld,
LIBERO, files) counts as the unnamed embodiment. Each arm's actions are its own action space even where
two arms share the controller's parametrisation (the same OSC delta moves a Panda and a Sawyer
differently), so:

- the tokenizer and the skill policy read no actions and train on every arm's episodes (``--embodiment``
  restricts the skill policy to some arms: setting (a)'s policy of one arm);
- Flow2Action and BC learn actions: a run over the labeled episodes of several embodiments without
  ``--embodiment`` is a one-line error naming them; ``--embodiment R`` (or ``R1,R2`` to say the mix is
  meant) selects them; action dimensions that differ never mix;
- every run records ``embodiment`` in its config (``data.embodiment``): the robots, action space and
  dimension of its episodes. At evaluate time a Flow2Action refuses an arm it was not trained for (it is
  that arm's action decoder); BC, the cross-arm baseline, runs on another arm whose action space and
  dimension are the same (that transfer is what it is compared on) and refuses any other.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from sofdata.errors import ConfigError

log = logging.getLogger(__name__)

UNNAMED = "(unnamed)"  # the embodiment of episodes whose source records none


def robot_of(ep: Any) -> str | None:
    emb = ep.embodiment
    return str(emb["robot"]) if emb and emb.get("robot") else None


def parse_embodiment(value: str | Sequence[str] | None) -> list[str] | None:
    """``"Panda"`` / ``"Panda,Sawyer"`` / ``["Panda", "Sawyer"]`` -> the robot names; None or empty: not chosen."""
    if value is None:
        return None
    names = [s.strip() for s in (value.split(",") if isinstance(value, str) else value)]
    names = [n for n in names if n]
    return names or None


def _counts(eps: Sequence[Any]) -> dict[str, int]:
    out: dict[str, int] = {}
    for ep in eps:
        name = robot_of(ep) or UNNAMED
        out[name] = out.get(name, 0) + 1
    return dict(sorted(out.items()))


def _listing(counts: dict[str, int]) -> str:
    return ", ".join(f"{k} ({v} episode{'s' if v != 1 else ''})" for k, v in counts.items())


def select_embodiment(eps: Sequence[Any], embodiment: str | Sequence[str] | None, *, what: str, actions: bool,
                      where: str = "") -> list[Any]:
    """The episodes of the chosen arms (all when none is chosen). ``actions``: the run learns actions, so
    episodes of several embodiments need a choice, and their action dimensions must agree."""
    chosen = parse_embodiment(embodiment)
    found = _counts(eps)
    at = f"{where}: " if where else ""
    if chosen is not None:
        lower = {k.lower(): k for k in found}
        unknown = [c for c in chosen if c.lower() not in lower]
        if unknown:
            raise ConfigError(f"{at}{what}: --embodiment {', '.join(unknown)}: no such episodes; found "
                              f"{_listing(found) or 'none'}")
        keep = {lower[c.lower()] for c in chosen}
        eps = [ep for ep in eps if (robot_of(ep) or UNNAMED) in keep]
    elif actions and len(found) > 1:
        raise ConfigError(f"{at}{what} learns actions, and the episodes come from several embodiments: "
                          f"{_listing(found)}; choose with --embodiment NAME (comma-separated to train on their mix)")
    if actions:
        dims = {}
        for ep in eps:
            emb = ep.embodiment or {}
            if emb.get("action_dim") is not None:
                dims.setdefault(int(emb["action_dim"]), robot_of(ep) or UNNAMED)
        if len(dims) > 1:
            raise ConfigError(f"{at}{what}: the chosen embodiments have different action dimensions ("
                              + ", ".join(f"{r} {d}-D" for d, r in sorted(dims.items())) + "); train one per arm")
    return list(eps)


def record(eps: Sequence[Any]) -> dict[str, Any] | None:
    """What a run records of its episodes' embodiments (None when none records one)."""
    robots = sorted({r for r in (robot_of(ep) for ep in eps) if r})
    if not robots:
        return None
    emb = next(ep.embodiment for ep in eps if robot_of(ep))
    return {"robots": robots, "action_space": emb.get("action_space"), "action_dim": emb.get("action_dim"),
            "control_hz": emb.get("control_hz"), "unnamed_episodes": sum(robot_of(ep) is None for ep in eps)}


def run_embodiment(run: Path) -> tuple[dict[str, Any] | None, dict[str, Any]]:
    """(the embodiment a training run recorded, its model config) from the run's config.json."""
    path = Path(run) / "config.json"
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise ConfigError(f"{path}: cannot read the run's config ({err})") from err
    return (doc.get("data") or {}).get("embodiment"), doc.get("config") or {}


def check_runs_for(robot: str, env_embodiment: dict[str, Any], *, flow2action: Path | None = None,
                   bc_run: Path | None = None) -> None:
    """One line where a run cannot drive ``robot`` (see the module's docstring for the rule)."""
    dim, space = env_embodiment.get("action_dim"), env_embodiment.get("action_space")
    for kind, run in (("Flow2Action", flow2action), ("BC", bc_run)):
        if run is None:
            continue
        rec, cfg = run_embodiment(run)
        trained_dim = cfg.get("action_dim")
        if trained_dim is not None and dim is not None and int(trained_dim) != int(dim):
            raise ConfigError(f"{run}: this {kind} predicts {trained_dim}-D actions; {robot} takes {dim}-D "
                              f"{space} actions: train one on {robot}'s episodes (--embodiment {robot})")
        if rec is None:
            log.warning("%s: the %s run records no embodiment; assuming it was trained for %s", run, kind, robot)
            continue
        robots = rec.get("robots") or []
        if robot in robots:
            continue
        trained = f"{'+'.join(robots)}'s {rec.get('action_space')} actions ({rec.get('action_dim')}-D)"
        if kind == "Flow2Action":
            raise ConfigError(f"{run}: this Flow2Action was trained on {trained} and does not drive {robot}: "
                              f"train one on {robot}'s labeled episodes (train-flow2action --embodiment {robot})")
        if rec.get("action_space") != space:
            raise ConfigError(f"{run}: this BC was trained on {trained}; {robot} takes {space} actions")
        log.info("%s: BC trained on %s runs on %s (same action space: the cross-arm baseline)", run, trained, robot)


__all__ = ["UNNAMED", "check_runs_for", "parse_embodiment", "record", "robot_of", "run_embodiment",
           "select_embodiment"]
