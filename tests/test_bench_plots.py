"""The benchmarks' pictures: the latency histogram and the render picture's title."""
from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from bench.plots import latency_histogram
from bench.render import Measurement, png_title, write_png


def test_latency_histogram_is_written_and_refuses_no_samples(tmp_path):
    rng = np.random.default_rng(0)
    path = tmp_path / "lat.png"
    latency_histogram(path, list(rng.gamma(4.0, 1.5, 500)), "tail-serve, 1 client")
    with Image.open(path) as im:
        assert im.size == (800, 400)
    with pytest.raises(ValueError, match="no latencies"):
        latency_histogram(tmp_path / "none.png", [], "x")


def test_render_picture_title_carries_the_json_figures(tmp_path):
    sample = np.zeros((2, 8, 8, 3), np.uint8)
    m = Measurement(frames=48, stock_s=4.0, fast_s=0.5, stock_cpu_s=8.0, fast_cpu_s=1.0, mean_abs_diff=2.8512,
                    per_view_diff=[3.1, 2.6], profile={}, stats_line="", sample=(sample, sample))
    title = png_title(m, "spatial", 0)
    assert "stock 12.00 frames/s" in title and "fast 96.00 frames/s" in title and "8.00x" in title
    assert "mean |diff| 2.851 / 255" in title and "spatial task 0, 48 frames" in title and "load " in title
    import matplotlib.figure

    seen = []
    original = matplotlib.figure.Figure.suptitle
    matplotlib.figure.Figure.suptitle = lambda self, t, **kw: seen.append(t) or original(self, t, **kw)
    try:
        write_png(str(tmp_path / "r.png"), m, ("agentview", "robot0_eye_in_hand"), title)
    finally:
        matplotlib.figure.Figure.suptitle = original
    assert seen == [title] and (tmp_path / "r.png").stat().st_size > 0
