"""Evaluation bookkeeping: Wilson 95% intervals and sampled-placement episode plans."""
from __future__ import annotations

import pytest

from sim_client.run_pool import make_jobs, placement_seed
from sim_client.stats import format_rate, rate_record, wilson_interval
from sim_client.suites import get_suite


def test_wilson_interval_known_values():
    assert wilson_interval(0, 0) is None
    lo, hi = wilson_interval(0, 10)
    assert lo == 0.0 and hi == pytest.approx(0.2775, abs=1e-4)
    lo, hi = wilson_interval(5, 10)
    assert (lo, hi) == (pytest.approx(0.2366, abs=1e-4), pytest.approx(0.7634, abs=1e-4))
    lo, hi = wilson_interval(20, 20)
    assert lo == pytest.approx(0.8389, abs=1e-4) and hi == 1.0
    assert rate_record(14, 20) == {"successes": 14, "episodes": 20, "rate": 0.7, "ci95": [0.4810, 0.8545]}
    assert format_rate(14, 20) == "14/20 = 70% [48-85%]"


def test_sampled_placements_plan_any_number_of_distinct_episodes(tmp_path):
    suite = get_suite("spatial")
    held_out = make_jobs(suite, [0, 1], 3, 0, None)
    assert [j.init_index for j in held_out] == [40, 41, 42, 40, 41, 42] and all(j.placement_seed is None for j in held_out)
    sampled = make_jobs(suite, [0, 1], 25, 7, str(tmp_path), "sampled")
    seeds = [j.placement_seed for j in sampled]
    assert len(sampled) == 50 and len(set(seeds)) == 50 and all(j.init_index == -1 for j in sampled)
    assert sampled[0].mcap_path.endswith(f"spatial_t0_placement{placement_seed(7, 0, 0)}_ep0.mcap")
    other = {j.placement_seed for j in make_jobs(suite, [0, 1], 25, 8, None, "sampled")}
    assert not other & set(seeds)  # another --seed draws other layouts


def test_run_summary_counts_policy_results_only_and_prints_their_interval():
    from sim_client.episode import EpisodeReport
    from sim_client.run_pool import RunConfig
    from sim_client.run_summary import format_table, summarize

    suite = get_suite("spatial")
    reports = [EpisodeReport("spatial", 0, 40, True, 120, 9.0, "success", latencies_ms=[10.0, 12.0]),
               EpisodeReport("spatial", 0, 41, False, 220, 17.0, "policy_failure", latencies_ms=[11.0]),
               EpisodeReport("spatial", 1, 40, False, 3, 1.0, "server_error", "tail-serve went away")]
    jobs = make_jobs(suite, [0, 1], 2, 0, None)
    config = RunConfig(suite="spatial", adapter="spatial")
    summary = summarize(config, suite, [0, 1], [jobs[0], jobs[1], jobs[2]], reports, interrupted=False)
    task0, task1 = summary["tasks"]
    assert (task0["successes"], task0["evaluated"], task0["success_ci95"]) == (1, 2, rate_record(1, 2)["ci95"])
    assert task1["evaluated"] == 0 and task1["success_rate"] is None and task1["not_evaluated"] == 1
    assert summary["overall"]["statuses"] == {"policy_failure": 1, "server_error": 1, "success": 1}
    table = format_table(summary)
    assert format_rate(1, 2) in table and "not evaluated: 1 server_error" in table


def test_interrupted_episodes_are_filed_as_interrupted_not_as_server_problems():
    from sim_client.episode import EpisodeReport
    from sim_client.run_pool import RunConfig
    from sim_client.run_summary import format_table, summarize

    suite = get_suite("spatial")
    reports = [EpisodeReport("spatial", 0, 40, False, 7, 3.0, "interrupted", "interrupted (Ctrl-C) at step 7"),
               EpisodeReport("spatial", 0, 41, False, 0, 0.0, "interrupted", "interrupted before it started"),
               EpisodeReport("spatial", 0, 42, False, 3, 1.0, "server_gone", "tail-serve stopped answering")]
    jobs = make_jobs(suite, [0], 3, 0, None)
    table = format_table(summarize(RunConfig(suite="spatial", adapter="spatial"), suite, [0], jobs, reports, True))
    last = table.splitlines()[-1]
    assert last == ("not evaluated: 1 server_gone (server or run problems, not policy failures); "
                    "2 interrupted (stopped by Ctrl-C, not policy failures)")
    only = format_table(summarize(RunConfig(suite="spatial", adapter="spatial"), suite, [0], jobs[:1], reports[:1], True))
    assert only.splitlines()[-1] == "not evaluated: 1 interrupted (stopped by Ctrl-C, not policy failures)"
