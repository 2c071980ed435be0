"""Wide placements: the benchmark's own object regions, widened about their centres.

LIBERO draws each movable object's start from a small BDDL region (a few centimetres:
the bowl of spatial task 1 varies by a std of 0.9 cm). A policy that replays the mean path
of its demonstrations succeeds there without looking. `widen(env, scale)` scales every
movable object's sampling interval about its centre by `scale` (fixtures stay where the
benchmark puts them), so the same sampler, with its own collision checks between objects
(robosuite's ObjectPositionSampler retries a draw until no two objects' horizontal radii
overlap), draws layouts that vary `scale` times as much.

The interval widened is the one the sampler actually draws from: LIBERO's regions are
narrower than the objects' radii, and with `ensure_object_boundary_in_range` the draw is
uniform between (lo + r, hi - r) in whichever order they fall. A widened interval is clipped
so that the object stays on the table (its centre at least its radius inside the edge);
`clipped` in the report names the objects where that happened.

The sampler's collision check takes every object as a disc of its `horizontal_radius`
(2.5 cm for the spatial suite's bowls, whose rims are wider); in widened regions two objects
can be drawn into each other and thrown apart when the contacts resolve. `displaced` finds
such layouts after the reset's settling, and TaskEnv.reset_sampled draws again.
"""
from __future__ import annotations

import contextlib
from dataclasses import dataclass

import numpy as np

MAX_SCALE = 10.0


def scale_problem(scale: float, name: str = "placement scale") -> str | None:
    """One line saying why `scale` is no widening factor to draw with, or None."""
    if not 1.0 <= scale <= MAX_SCALE:
        return f"{name} must be in 1-{MAX_SCALE:g}, got {scale:g}"
    return None


@dataclass(frozen=True)
class Start:
    """Where an episode starts: a fixed LIBERO init state, or a sampled layout.

    init_index >= 0: that fixed state (placement_seed None). Otherwise the layout of
    placement seed `placement_seed` drawn by the benchmark's sampler with its regions
    widened `placement_scale` times (1.0: the benchmark's own regions)."""
    init_index: int = -1
    placement_seed: int | None = None
    placement_scale: float = 1.0

    def __post_init__(self) -> None:
        if (self.init_index >= 0) == (self.placement_seed is not None):
            raise ValueError("a Start is either an init index or a placement seed")
        problem = scale_problem(self.placement_scale)
        if problem:
            raise ValueError(problem)

    @property
    def mode(self) -> str:
        if self.placement_seed is None:
            return "init"
        return "sampled" if self.placement_scale == 1.0 else "wide"

    def label(self) -> str:
        if self.placement_seed is None:
            return f"init{self.init_index}"
        suffix = "" if self.placement_scale == 1.0 else f"x{self.placement_scale:g}"
        return f"placement{self.placement_seed}{suffix}"


def _movable_samplers(libero_env) -> list:
    """The placement samplers of movable objects (fixtures stay where the benchmark puts them)."""
    fixtures = getattr(libero_env, "fixtures_dict", {})
    out = []
    for sampler in libero_env.placement_initializer.samplers.values():
        names = [o.name for o in getattr(sampler, "mujoco_objects", [])]
        if names and not any(n in fixtures for n in names) and hasattr(sampler, "x_ranges"):
            out.append(sampler)
    return out


def _drawn_interval(lo: float, hi: float, radius: float, inside: bool) -> tuple[float, float]:
    """The interval the sampler's uniform draw covers (see the module docstring)."""
    if inside:
        lo, hi = lo + radius, hi - radius
    return min(lo, hi), max(lo, hi)


@dataclass
class Region:
    """One movable object's widened sampling interval, in the sampler's reference frame."""
    object: str
    x: tuple[float, float]
    y: tuple[float, float]
    default_x: tuple[float, float]
    default_y: tuple[float, float]
    clipped: bool
    reference: tuple[float, float]  # the sampler's reference position (x, y), world frame


def widened_regions(libero_env, scale: float) -> list[Region]:
    """Every movable object's interval under `scale`, clipped to the table."""
    half = np.asarray(getattr(libero_env, "table_full_size", (1.0, 1.2, 0.05))[:2], dtype=float) / 2
    regions = []
    for sampler in _movable_samplers(libero_env):
        obj = sampler.mujoco_objects[0]
        r = float(obj.horizontal_radius)
        inside = bool(sampler.ensure_object_boundary_in_range)
        # Regions are given relative to the sampler's reference position, the table's centre
        # in LIBERO's table scenes (workspace_offset); the table edge is +-half from it.
        ref = np.asarray(getattr(libero_env, "workspace_offset", (0, 0, 0)), dtype=float)[:2]
        ref_s = np.asarray(sampler.reference_pos, dtype=float)[:2]
        out, default, clipped = [], [], False
        for axis, ranges in ((0, sampler.x_ranges), (1, sampler.y_ranges)):
            lo, hi = _drawn_interval(float(ranges[0][0]), float(ranges[0][1]), r, inside)
            c, h = (lo + hi) / 2, (hi - lo) / 2 * scale
            edge_lo = ref[axis] - ref_s[axis] - half[axis] + r
            edge_hi = ref[axis] - ref_s[axis] + half[axis] - r
            wlo, whi = max(c - h, edge_lo), min(c + h, edge_hi)
            clipped |= (wlo, whi) != (c - h, c + h)
            out.append((wlo, whi))
            default.append((lo, hi))
        regions.append(Region(obj.name, out[0], out[1], default[0], default[1], clipped,
                              (float(ref_s[0]), float(ref_s[1]))))
    return regions


DISPLACED_TOLERANCE_M = 0.01


def displaced(libero_env, regions: list[Region], tolerance: float = DISPLACED_TOLERANCE_M) -> list[str]:
    """Objects that, after the reset's settling, lie farther than `tolerance` outside the
    interval they were drawn from: thrown by an overlap the sampler's disc check missed."""
    out = []
    for r in regions:
        body = libero_env.obj_body_id.get(r.object)
        if body is None:
            continue
        xy = np.asarray(libero_env.sim.data.body_xpos[body][:2]) - r.reference
        if not (r.x[0] - tolerance <= xy[0] <= r.x[1] + tolerance and r.y[0] - tolerance <= xy[1] <= r.y[1] + tolerance):
            out.append(r.object)
    return out


@contextlib.contextmanager
def widen(libero_env, scale: float):
    """Within the block, the env's placement sampler draws movable objects from their regions
    widened `scale` times (multi-region samplers: the first region, as the spatial, goal
    and object suites use). scale 1.0 changes nothing."""
    if scale == 1.0:
        yield []
        return
    samplers = _movable_samplers(libero_env)
    regions = widened_regions(libero_env, scale)
    patched = []
    try:
        for sampler, region in zip(samplers, regions):
            # Instance attributes shadow the class's draw; the sampler's retry loop, rotation and
            # collision check are untouched.
            sampler._sample_x = lambda _r, lo_hi=region.x: np.random.uniform(*lo_hi)
            sampler._sample_y = lambda _r, lo_hi=region.y: np.random.uniform(*lo_hi)
            patched.append(sampler)
        yield regions
    finally:
        for sampler in patched:
            del sampler._sample_x, sampler._sample_y
