"""The one percentile definition (toolbox/percentile.py): nearest rank, and tail-serve's and
tail-sim's latency figures both come from it."""
import numpy as np
import pytest

from toolbox.percentile import p50_p99, percentile


def test_nearest_rank_is_a_measured_value():
    values = list(range(100, 0, -1))  # order does not matter
    assert (percentile(values, 0), percentile(values, 50), percentile(values, 99), percentile(values, 100)) == (1, 50, 99, 100)
    assert percentile(values, 29) == 29  # 29 * 100 / 100 in floats is not quite 29
    # never an interpolation between two values (linear interpolation would give 25 and 39.7)
    assert percentile([10, 20, 30, 40], 50) == 20 and percentile([10, 20, 30, 40], 99) == 40
    assert percentile([7.5], 99) == 7.5 and percentile([2, 1], 50) == 1
    assert percentile([], 50) is None and p50_p99([]) == (None, None)
    p50, p99 = p50_p99(np.array([3.14159, 1, 2], dtype=np.float32), 2)
    assert (p50, p99) == (2.0, 3.14) and type(p99) is float  # numpy scalars come back as JSON-ready floats
    with pytest.raises(ValueError):
        percentile([1.0], 101)


def test_the_server_and_the_client_report_the_same_figures():
    from server.wire.metrics import ServingStats, _Row
    from sim_client.episode import EpisodeReport
    from sim_client.run_summary import _aggregate

    latencies = [float(x) for x in np.random.default_rng(0).exponential(5.0, 300).round(3)]
    expected = (percentile(latencies, 50), percentile(latencies, 99))
    stats, row = ServingStats(), _Row()
    stats.record(latencies, 0, len(latencies))
    for x in latencies:
        row.add(x)
    served = stats.snapshot()
    assert (served["p50_ms"], served["p99_ms"]) == pytest.approx(expected, abs=0.005)
    assert row.percentiles() == pytest.approx(expected, abs=0.005)
    report = EpisodeReport("spatial", 0, 40, True, 10, 1.0, "success", latencies_ms=latencies)
    overall = _aggregate([report])
    assert (overall["latency_p50_ms"], overall["latency_p99_ms"]) == pytest.approx(expected, abs=0.0005)
