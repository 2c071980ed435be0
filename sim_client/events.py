"""Per-episode events from the simulator's privileged state: where the hand grasped and
released, against where the goal's objects were.

The target is what the goal's first plan step acts on (the scripted expert's plan order,
with steps that already hold at the start left out, so a competent policy's first grasp
is on it):
  on / in          target = the moved object (its body position); destination = the
                   predicate's second argument: an object's body position, or for a fixture
                   region or site (a drawer's region, a cabinet top, a stove's cook region)
                   that site's position
  open / close     target = the articulated region (its site moves with the drawer or
                   door: where a grasp on the handle should follow); no destination
  turnon / turnoff target = the fixture's body (the knob is fixed on it); no destination
Grasp: the first step whose action commands the gripper closed (action[-1] > 0; episodes
start open, the reset settles with the gripper open); release: the first step after it
that commands it open. Positions are world-frame metres read in the state the action was
computed from (before the step); the hand is the end-effector site (low_dim's ee_states).
The tracker only reads the simulation: what the policy receives is unchanged.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

import numpy as np

log = logging.getLogger("tail-sim")

DIGITS = 5  # 0.01 mm
PLACE, ARTICULATE, SWITCH = "place", "articulate", "switch"
KIND_OF = {"on": PLACE, "in": PLACE, "open": ARTICULATE, "close": ARTICULATE,
           "turnon": SWITCH, "turnoff": SWITCH}


@dataclass(frozen=True)
class GoalTarget:
    predicate: list[str]     # the plan step, e.g. ["on", "akita_black_bowl_1", "plate_1"]
    kind: str                # place | articulate | switch
    target: str
    destination: str | None  # None unless kind == place


def goal_target(scene: Any) -> GoalTarget:
    """The first plan step of the task's BDDL goal (sim_client.expert.scripted.plan_goal)."""
    from sim_client.expert.scripted import _articulated_regions, plan_goal

    plan = plan_goal(scene.le.parsed_problem["goal_state"], _articulated_regions(scene))
    steps = [p for p in plan if p[0] in KIND_OF and len(p) >= 2]
    if not steps:
        raise ValueError(f"no goal predicate to track in {plan}")

    def pending(p: list[str]) -> bool:
        try:
            return not scene.holds(p[:3] if KIND_OF[p[0]] == PLACE else p[:2])
        except Exception:  # a predicate LIBERO cannot evaluate now: keep it
            return True

    first = next((p for p in steps if pending(p)), steps[0])
    kind = KIND_OF[first[0]]
    return GoalTarget(predicate=[str(x) for x in first], kind=kind, target=first[1],
                      destination=first[2] if kind == PLACE and len(first) > 2 else None)


def position(scene: Any, name: str) -> np.ndarray:
    """World position of a region/site, an object or fixture body, or any named body."""
    if scene.is_site(name):
        return scene.site_pos(name)
    body = scene.le.obj_body_id.get(name)
    if body is None:
        body = scene.m.body(name).id
    return np.array(scene.d.xpos[int(body)])


def _point(p: np.ndarray | None) -> list[float] | None:
    return None if p is None else [round(float(v), DIGITS) for v in p]


class EventTracker:
    """Follows one episode: `attach(env)` right after the reset, `before_step(step, action)`
    before each env.step, `to_dict()` at the end (None when the env has no privileged
    state or the goal has nothing to track)."""

    def __init__(self, env: Any):
        from sim_client.expert.geometry import Scene

        self.env = env
        self.scene = Scene(env.libero_env)
        self.goal = goal_target(self.scene)
        self._eef_site = env.libero_env.robots[0].eef_site_id
        self.target_start = self._target()
        self.destination_start = self._destination()
        self.grasp: dict[str, Any] | None = None
        self.release: dict[str, Any] | None = None

    @classmethod
    def attach(cls, env: Any) -> "EventTracker | None":
        if getattr(env, "libero_env", None) is None:
            return None
        try:
            return cls(env)
        except Exception as e:  # never let the measurement break an episode
            log.warning("episode events not recorded: %s: %s", type(e).__name__, e)
            return None

    def _target(self) -> np.ndarray:
        return position(self.scene, self.goal.target)

    def _destination(self) -> np.ndarray | None:
        return None if self.goal.destination is None else position(self.scene, self.goal.destination)

    def hand(self) -> np.ndarray:
        return np.array(self.scene.sim.data.site_xpos[self._eef_site])

    def before_step(self, step: int, action: Any) -> None:
        if self.release is not None:
            return
        command = float(np.asarray(action, dtype=np.float64).reshape(-1)[-1])
        if not np.isfinite(command):
            return  # the env refuses this action; it commands nothing
        closing = command > 0
        if closing and self.grasp is None:
            self.grasp = {"step": int(step), "hand": _point(self.hand()), "target": _point(self._target())}
        elif not closing and self.grasp is not None:
            self.release = {"step": int(step), "hand": _point(self.hand()), "target": _point(self._target()),
                            "destination": _point(self._destination())}

    def to_dict(self) -> dict[str, Any]:
        g = self.goal
        return {"predicate": g.predicate, "kind": g.kind, "target": g.target, "destination": g.destination,
                "target_start": _point(self.target_start),
                "destination_start": _point(self.destination_start),
                "grasp": self.grasp, "release": self.release}


class TrackedEnv:
    """A TaskEnv whose steps feed an EventTracker (for actors that step the env themselves,
    such as the scripted expert). The tracker starts at the first step after a reset:
    nothing moves between a reset and the first action. `layout`, if given, replaces every
    reset (e.g. lambda: env.reset_sampled(seed)), whatever the actor asks for. Everything
    else is the wrapped env's."""

    def __init__(self, env: Any, layout: Any = None):
        self._wrapped = env
        self._layout = layout
        self.tracker: EventTracker | None = None
        self._steps = 0

    def _reset(self, name: str, args: tuple, kwargs: dict):
        self.tracker, self._steps = None, 0
        return self._layout() if self._layout is not None else getattr(self._wrapped, name)(*args, **kwargs)

    def reset(self, *args, **kwargs):
        return self._reset("reset", args, kwargs)

    def reset_start(self, *args, **kwargs):
        return self._reset("reset_start", args, kwargs)

    def reset_sampled(self, *args, **kwargs):
        return self._reset("reset_sampled", args, kwargs)

    def step(self, action):
        if self._steps == 0:
            self.tracker = EventTracker.attach(self._wrapped)
        if self.tracker is not None:
            self.tracker.before_step(self._steps, action)
        self._steps += 1
        return self._wrapped.step(action)

    def events(self) -> dict[str, Any] | None:
        return None if self.tracker is None else self.tracker.to_dict()

    def __getattr__(self, name: str):
        return getattr(self._wrapped, name)
