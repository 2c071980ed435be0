"""tail-bench serve --capacity: the arrival schedule and its pacing on a fake clock, the payloads
against the wire schema, the robot-count search, and one short real run against tail-serve on
loopback (no timing asserted beyond the achieved rate: speed lives in the benchmark's output)."""
from __future__ import annotations

import json
import math
from collections import Counter

import numpy as np
import pytest

from bench.capacity import FRAMES, Payloads, pace, robot_counts, schedule, zipf_weights
from tail_client.protocol import ActRequest, decode, encode

IDS = [f"ad{i}" for i in range(20)]


def by_robot(steps):
    out: dict[int, list] = {}
    for s in steps:
        out.setdefault(s.robot, []).append(s)
    return out


@pytest.mark.parametrize("seed", [3, 11])
def test_each_robot_steps_at_the_rate_with_its_own_phase_and_bounded_jitter(seed):
    rate, seconds, jitter = 10.0, 20.0, 0.2
    steps = schedule(30, rate, seconds, IDS, seed=seed, jitter=jitter)
    assert [s.at for s in steps] == sorted(s.at for s in steps)
    robots = by_robot(steps)
    assert set(robots) == set(range(30))
    period = 1 / rate
    for mine in robots.values():
        assert abs(len(mine) - seconds * rate) <= 1
        gaps = np.diff([s.at for s in mine])
        assert gaps.min() >= period * (1 - jitter) - 1e-9 and gaps.max() <= period * (1 + jitter) + 1e-9
        assert abs(gaps.mean() - period) < 0.01 * period
    phases = sorted(mine[0].at for mine in robots.values())
    assert phases[0] >= 0 and phases[-1] <= period * (1 + jitter) and len(set(np.round(phases, 6))) == 30   # spread, each its own
    assert len(steps) / seconds == pytest.approx(30 * rate, rel=0.01)


def test_no_jitter_means_exact_periods_and_the_same_seed_the_same_schedule():
    steps = schedule(5, 20.0, 3.0, IDS, seed=1, jitter=0.0)
    for mine in by_robot(steps).values():
        assert np.allclose(np.diff([s.at for s in mine]), 0.05)
    assert schedule(8, 10.0, 5.0, IDS, seed=7) == schedule(8, 10.0, 5.0, IDS, seed=7)
    assert schedule(8, 10.0, 5.0, IDS, seed=7) != schedule(8, 10.0, 5.0, IDS, seed=8)


def test_episodes_count_steps_from_zero_on_one_adapter_and_sessions_are_distinct():
    steps = schedule(6, 10.0, 30.0, IDS, seed=2, episode_steps=20, tag="x")
    sessions: dict[str, list] = {}
    for s in steps:
        sessions.setdefault(s.session, []).append(s)
    assert len(sessions) > 6                         # episodes end and new sessions begin
    for name, mine in sessions.items():
        assert name.startswith("x") and [s.step for s in mine] == list(range(len(mine)))
        assert len({s.adapter for s in mine}) == 1 and len({s.robot for s in mine}) == 1
        assert len(mine) <= 30                        # 0.5-1.5x episode_steps
    assert {s.frame for s in steps} <= set(range(FRAMES))


def test_adapter_popularity_follows_zipf():
    steps = schedule(400, 10.0, 10.0, IDS, seed=0, episode_steps=2, zipf=1.1)
    firsts = Counter(s.adapter for s in steps if s.step == 0)     # one draw per episode
    total = sum(firsts.values())
    weights = zipf_weights(len(IDS), 1.1)
    for i in (0, 1, 2, 5):
        assert firsts[IDS[i]] / total == pytest.approx(weights[i], abs=0.02)
    assert firsts[IDS[0]] > firsts[IDS[1]] > firsts[IDS[4]]


def test_pacing_on_a_fake_clock_sends_each_step_when_due_and_a_late_one_at_once():
    steps = schedule(3, 10.0, 2.0, IDS, seed=4, jitter=0.1)
    now = [100.0]
    sent, windows = [], []

    def sleep(dt):
        assert dt > 0
        now[0] += dt

    def send(i, s, due, at):
        sent.append((i, due, at))
        if i == 5:
            now[0] += 0.5                             # a stall: the steps due meanwhile go out at once

    pace(steps, 100.0, send, clock=lambda: now[0], sleep=sleep, warmup_s=1.0,
         window_starts=lambda: windows.append(now[0]))
    assert [i for i, _, _ in sent] == list(range(len(steps)))
    assert all(due == pytest.approx(100.0 + s.at) for (_, due, _), s in zip(sent, steps))
    assert all(at >= due - 1e-9 for _, due, at in sent)
    resumed = 100.0 + steps[5].at + 0.5
    for i, due, at in sent:                           # due during the stall: sent at once when it ends
        assert at == pytest.approx(resumed if i > 5 and due < resumed else due)
    assert sum(1 for i, due, _ in sent if i > 5 and due < resumed) >= 10
    assert len(windows) == 1 and windows[0] <= 100.0 + next(s.at for s in steps if s.at >= 1.0)


def test_payloads_are_the_wire_schema_byte_for_byte():
    payloads = Payloads(32, seed=0)
    steps = schedule(2, 10.0, 1.0, IDS, seed=0)
    rng = np.random.default_rng(0)
    from bench.testkit import observation

    frames = [observation(rng, 32) for _ in range(FRAMES)]
    for s in steps[:5]:
        data = payloads.request(s, client_time_ns=123)
        images, state = frames[s.frame]
        assert data == encode(ActRequest(s.adapter, s.session, s.step, images, state, "pick up the bowl",
                                         reset=s.step == 0, client_time_ns=123))
        req = decode(data, ActRequest)
        assert (req.adapter_id, req.step, req.reset) == (s.adapter, s.step, s.step == 0)


def test_robot_count_search_finds_the_boundary_within_its_resolution():
    calls = []

    def held(n):
        calls.append(n)
        return n <= 37

    best, capped = robot_counts(8, 512, held, max_levels=12)
    assert 34 <= best <= 37 and not capped and len(calls) <= 12
    assert calls[:3] == [8, 16, 32]
    assert robot_counts(8, 64, lambda n: True, 12) == (64, True)
    assert robot_counts(8, 64, lambda n: False, 12) == (0, False)
    assert robot_counts(4, 64, lambda n: n <= 2, 12)[0] == 2
    assert robot_counts(8, 10**6, lambda n: True, 3) == (32, False)         # bounded in levels


def held_by_the_rule(result: dict, row: dict) -> bool:
    """A level's `held` recomputed from its own fields and the result's rule."""
    bound = float(result["rule"]["p99_ms"].split()[-1])
    share = float(result["rule"]["on_time"].split()[-1])
    return row["failed"] == 0 and row["replies"] > 0 and row["p99_ms"] <= bound and row["on_time"] >= share


def test_a_short_real_capacity_run(capsys, tmp_path):
    from bench.serve import main

    rc = main(["--capacity", "--preset", "small", "--json", "--robots", "2,3", "--rate", "10", "--adapters", "5",
               "--level-seconds", "3", "--warmup-seconds", "1", "--threads", "1", "--work-dir", str(tmp_path),
               "--plot", str(tmp_path / "capacity.png")])
    assert rc == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    for key in ("robots_at_rate", "levels", "rule", "rate_hz", "adapters", "capped_at_max_robots", "cpu_count"):
        assert key in result, key
    assert sorted(result["levels"]) == ["2", "3"]
    for n, level in result["levels"].items():
        for key in ("asked_per_s", "achieved_per_s", "p50_ms", "p99_ms", "max_ms", "late", "failed", "on_time",
                    "server_cpu_ms_per_reply", "generator_cpu_ms_per_request", "send_lag_p99_ms", "held"):
            assert key in level, key
        assert level["failed"] == 0 and level["replies"] == level["steps"] > 0
        assert level["asked_per_s"] == pytest.approx(10 * int(n), rel=0.1)
        assert level["achieved_per_s"] == pytest.approx(level["asked_per_s"], rel=0.15)
        assert 0 < level["p50_ms"] <= level["p99_ms"] <= level["max_ms"]
        assert level["server_cpu_ms_per_reply"] > 0 and math.isfinite(level["generator_cpu_ms_per_request"])
        assert level["held"] == held_by_the_rule(result, level)
    # robots_at_rate: the largest count whose row held (0 when none did), and its per-reply costs
    best = max([int(n) for n, level in result["levels"].items() if level["held"]], default=0)
    assert result["robots_at_rate"] == best
    if best:
        at = result["levels"][str(best)]
        assert result["server_cpu_ms_per_reply"] == at["server_cpu_ms_per_reply"]
        assert result["robots_per_server_core"] == pytest.approx(1000 / (at["server_cpu_ms_per_reply"] * 10), abs=0.1)
    assert (tmp_path / "capacity.png").stat().st_size > 0


def test_capacity_refuses_bad_options_in_one_line(capsys):
    from bench.serve import main

    assert main(["--capacity", "--rate", "0"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--rate" in err
