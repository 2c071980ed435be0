"""ScriptedExpert: demonstrations from privileged simulator state and the task's BDDL goal.

The goal's predicates (`on`, `in`, `open`, `close`, `turnon`, `turnoff`) become an ordered
plan of skills (sim_client/expert/skills.py, fixtures.py): fixtures are switched and
drawers opened before objects go in, drawers are closed after. Each step of the plan is skipped if its
predicate already holds and retried (budget permitting) if it does not hold afterwards.
The episode ends at the first step where the whole BDDL goal holds, like LIBERO's demos.

Per-object grasp parameters live in sim_client/expert/grasp_params.json; motion style and
noise are drawn from a generator seeded by (seed, init index or placement seed), so runs are repeatable
and different demonstrations of one task differ.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from sim_client.env import TaskEnv
from sim_client.placements import Start
from sim_client.expert.geometry import Scene
from sim_client.expert.motion import EpisodeOver, Motion
from sim_client.expert import fixtures
from sim_client.expert import skills
from sim_client.expert.grasp import SkillFailed, grasp_params
from sim_client.suites import TaskSpec

MAX_ATTEMPTS_PER_PREDICATE = 3
ROOM_STEP = ("open", "room")  # ["open", X, "room"]: open X enough to put something in


@dataclass
class ExpertEpisode:
    actions: np.ndarray            # (T, 7) float32
    sim_states: np.ndarray         # (T, S) float64, state before each action
    low_dim: dict = field(default_factory=dict)  # joint_states (T,7), gripper_states (T,2), ee_states (T,6)
    rewards: np.ndarray = None     # (T,) float32
    dones: np.ndarray = None       # (T,) uint8, 1 at the last step of a successful episode
    success: bool = False
    steps: int = 0
    reason: str = ""               # '' on success, else why it failed
    init_index: int = -1


def plan_goal(goal_state: list[list[str]], articulated: dict[str, str] | None = None) -> list[list[str]]:
    """Order the goal's predicates into an executable sequence.

    Switches first (turnon/turnoff), then openings, then closing drawers that nothing is
    put into, then placements, then the remaining closings. Putting something `in` an
    articulated region (a drawer, the microwave) needs room: a `["open", X, "room"]`
    step is added before the placements (skipped at run time if X is open already). For
    a drawer it opens only as far as leaves the objects in front of it reachable (a
    fully opened top drawer can overhang the bowl that is to go into it); if the goal
    itself asks for X open, that `open` comes after the placements and finishes the job.
    """
    goal_state = [list(p) for p in goal_state]
    articulated = articulated or {}
    filled = {p[2] for p in goal_state if p[0] == "in" and len(p) == 3}
    filled |= {articulated[r] for r in filled if r in articulated}
    openers = []
    for region in sorted(filled & set(articulated)):
        opener = [ROOM_STEP[0], articulated[region], ROOM_STEP[1]]
        if opener not in openers:
            openers.append(opener)
    goal_state += openers
    roomed = {p[1] for p in openers}

    def rank(p: list[str]) -> int:
        kind = p[0]
        if kind in ("turnon", "turnoff"):
            return 0
        if kind == "open":
            return 4 if len(p) == 2 and p[1] in roomed else 1
        if kind == "close" and p[1] not in filled:
            return 2
        if kind in ("on", "in"):
            return 3
        return 4

    return sorted(goal_state, key=rank)  # stable: keeps BDDL order within a rank


def _run_predicate(scene: Scene, motion: Motion, pred: list[str]) -> None:
    kind = pred[0]
    if kind in ("on", "in"):
        obj, target = pred[1], pred[2]
        if kind == "on" and grasp_params(obj).get("push"):
            try:
                skills.push(scene, motion, obj, target)
            except SkillFailed:
                # no room behind it (a cabinet in the way): drag it by the rim instead
                skills.drag(scene, motion, obj, target)
        else:
            skills.pick_place(scene, motion, obj, target, kind)
    elif kind in ("open", "close"):
        fixture, joints = fixtures.fixture_of(scene, pred[1])
        slide = scene.m.jnt_type[scene.m.joint(joints[0]).id] == 2
        if slide:
            fixtures.drawer(scene, motion, pred[1], want_open=kind == "open", room=_is_room_step(pred))
        else:
            fixtures.hinge_door(scene, motion, pred[1], want_open=kind == "open")
    elif kind in ("turnon", "turnoff"):
        fixtures.knob(scene, motion, pred[1], want_on=kind == "turnon")
    else:
        raise SkillFailed(f"no skill for predicate {pred}")


def _is_room_step(pred: list[str]) -> bool:
    return len(pred) == 3 and (pred[0], pred[2]) == ROOM_STEP


def _step_done(scene: Scene, pred: list[str], tried: int) -> bool:
    """Whether a plan step holds. A room step holds once the fixture is open, or, for a
    drawer opened part-way on purpose, once it has been run."""
    if _is_room_step(pred):
        if scene.holds(pred[:2]):
            return True
        _, joints = fixtures.fixture_of(scene, pred[1])
        slide = scene.m.jnt_type[scene.m.joint(joints[0]).id] == 2
        return slide and tried > 0
    return scene.holds(pred)


def _articulated_regions(scene: Scene) -> dict[str, str]:
    """Region -> what to `open` before putting something in it (drawers, the microwave)."""
    out = {name: name for name, site in scene.le.object_sites_dict.items() if site.joints}
    for name, fixture in scene.le.fixtures_dict.items():
        art = getattr(fixture, "object_properties", {}).get("articulation", {})
        if art.get("default_open_ranges") and fixture.joints:
            # a fixture's own contain region (microwave_1_heating_region) opens with it
            for site in scene.le.object_sites_dict:
                if site.startswith(name + "_") and site not in out:
                    out[site] = name
    return out


class ScriptedExpert:
    def __init__(self, task_spec: TaskSpec, seed: int = 0):
        self.task = task_spec
        self.seed = int(seed)

    def run(self, env: TaskEnv, start: "int | Start", max_steps: int) -> ExpertEpisode:
        """One episode from `start`: an init index, or a sim_client.placements.Start."""
        if not isinstance(start, Start):
            start = Start(init_index=int(start))
        env.reset_start(start)
        key = start.init_index if start.placement_seed is None else (1 << 40) + start.placement_seed
        rng = np.random.default_rng([self.seed, int(key)])
        motion = Motion(env, rng, max_steps)
        scene = Scene(env.libero_env)
        plan = plan_goal(env.libero_env.parsed_problem["goal_state"], _articulated_regions(scene))
        reason = ""
        try:
            motion.wait_until_still()
            for pred in plan:
                for attempt in range(MAX_ATTEMPTS_PER_PREDICATE):
                    if _step_done(scene, pred, attempt):
                        break
                    try:
                        _run_predicate(scene, motion, pred)
                        motion.hold(3)  # let released objects settle before checking
                    except SkillFailed as e:
                        reason = str(e)
                    except (ValueError, IndexError, ZeroDivisionError, FloatingPointError) as e:
                        # a geometry case the skill does not handle: report, don't crash
                        # a whole generation run
                        reason = f"skill error on {' '.join(pred)}: {type(e).__name__}: {e}"
                        raise EpisodeOver(reason) from None
                        motion.open_gripper(4)
                        motion.move_to(motion.eef_pos() + [0, 0, 0.08], tol=0.02, max_steps=15)
                if not _step_done(scene, pred, MAX_ATTEMPTS_PER_PREDICATE):
                    raise EpisodeOver(reason or f"{' '.join(pred[:3 if pred[0] in ('on', 'in') else 2])} does not hold")
            # every predicate held on its own; wait briefly for the whole goal to hold
            motion.hold(10)
            reason = "goal predicates held one by one but not together"
        except EpisodeOver as e:
            if not motion.success:
                reason = reason or str(e)
        return self._episode(motion, start.init_index, reason)

    @staticmethod
    def _episode(motion: Motion, init_index: int, reason: str) -> ExpertEpisode:
        rec = motion.rec
        t = len(rec.actions)
        dones = np.zeros(t, dtype=np.uint8)
        if motion.success and t:
            dones[-1] = 1
        return ExpertEpisode(
            actions=np.asarray(rec.actions, dtype=np.float32).reshape(t, 7),
            sim_states=np.asarray(rec.sim_states, dtype=np.float64),
            low_dim={
                "joint_states": np.asarray(rec.joint_states, dtype=np.float64).reshape(t, 7),
                "gripper_states": np.asarray(rec.gripper_states, dtype=np.float64).reshape(t, 2),
                "ee_states": np.asarray(rec.ee_states, dtype=np.float64).reshape(t, 6),
            },
            rewards=np.asarray(rec.rewards, dtype=np.float32),
            dones=dones,
            success=motion.success,
            steps=t,
            reason="" if motion.success else (reason or "unknown"),
            init_index=int(init_index),
        )
