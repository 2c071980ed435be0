"""tail-bench cpu-profile: the categories a sampled stack falls in, the per-reply sums, the
per-thread table, and one short real run of tail-serve under the sampling launcher."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from bench.cpu_profile import COPIES, breakdown, categorize, per_thread, top_lines

ROOT = Path(__file__).resolve().parent.parent
LOOP = "server/process/cli.py:main;server/process/app.py:serve_forever;server/scheduling/batcher.py:serve"


def test_the_innermost_named_frame_decides_and_protocol_frames_make_decode_or_encode():
    assert categorize(f"{LOOP};server/scheduling/batcher.py:_collect;server/scheduling/batcher.py:_next:198") == \
        "intake: polling the channels"
    assert categorize(f"{LOOP};server/scheduling/batcher.py:_collect;server/scheduling/batcher.py:poll;server/scheduling/batcher.py:submit;"
                      "tail_client/protocol.py:decode;tail_client/protocol.py:_unpack:230") == "decode request"
    assert categorize(f"{LOOP};server/scheduling/batcher.py:_process;server/scheduling/batcher.py:_compute;server/scheduling/batcher.py:_encode_reply;"
                      "tail_client/protocol.py:encode;tail_client/protocol.py:_pack:180") == "encode reply"
    assert categorize(f"{LOOP};server/scheduling/batcher.py:_process;server/scheduling/batcher.py:_compute;server/scheduling/isolation.py:run_isolated;"
                      "server/engine/engine.py:run;server/engine/engine.py:_run;server/engine/engine.py:_step_tokens;"
                      "policy/model.py:forward_embedded;torch/nn/modules/module.py:_call_impl:1750") == \
        "forward: model (vision, fusion, decoder, head)"
    assert categorize(f"{LOOP};server/scheduling/batcher.py:_process;server/scheduling/batcher.py:_compute;server/scheduling/isolation.py:run_isolated;"
                      "server/engine/engine.py:run;server/engine/engine.py:_by_graph:235") == "forward: step graph"
    assert categorize(f"{LOOP};server/scheduling/batcher.py:_process;server/scheduling/batcher.py:_compute;server/engine/engine.py:_run;"
                      "server/engine/engine.py:_step_tokens;server/engine/engine.py:<lambda>;policy/model.py:embed;"
                      "torch/nn/modules/conv.py:_conv_forward:560") == "forward: patch embedding (uint8 frames in)"
    assert categorize(f"{LOOP}:210") == "batch formation"
    assert categorize("threading.py:run;somewhere.py:f:3").startswith("other")


def test_a_server_line_that_copies_arrays_is_copies():
    lines = (ROOT / "server" / "scheduling" / "batcher.py").read_text().splitlines()
    at = next(i + 1 for i, line in enumerate(lines) if "req.images.copy()" in line)
    assert categorize(f"{LOOP};server/scheduling/batcher.py:_process;server/scheduling/batcher.py:_validate:{at}") == COPIES
    assert categorize(f"{LOOP};server/scheduling/batcher.py:_process;server/scheduling/batcher.py:_validate:{at - 2}") == \
        "validation (session check, history, adapter lookup)"


def test_breakdown_and_top_lines_are_ms_per_reply_and_sum_to_the_sampled_cpu():
    stacks = {f"{LOOP};server/scheduling/batcher.py:_next:198": 0.03, f"{LOOP};server/scheduling/batcher.py:_collect;server/scheduling/batcher.py:_next:198": 0.01,
              f"{LOOP};server/scheduling/batcher.py:_process;server/scheduling/batcher.py:_compute;server/scheduling/batcher.py:_reply:429": 0.02}
    per = breakdown(stacks, replies=10)
    assert per == {"intake: polling the channels": 4.0, "send reply (Zenoh)": 2.0}
    assert list(per) == sorted(per, key=lambda k: -per[k])
    assert top_lines(stacks, 10)[0] == {"where": "server/scheduling/batcher.py:_next:198", "ms_per_reply": 4.0}


def test_per_thread_names_the_main_thread_and_the_sampler():
    before = {100: ("python", 1.0), 101: ("net-0", 0.5), 102: ("python", 0.0)}
    after = {100: ("python", 2.0), 101: ("net-0", 0.6), 102: ("python", 0.1), 103: ("python", 0.2)}
    got = per_thread(before, after, pid=100, sampler_tid=102, replies=100)
    assert got == {"main (batcher loop)": 10.0, "python": 2.0, "sampler (the profiler itself)": 1.0, "net-0": 1.0}


def test_a_short_real_profile(capsys, tmp_path):
    from bench.cpu_profile import main

    stacks = tmp_path / "stacks.txt"
    rc = main(["--robots", "2", "--seconds", "2", "--warmup-seconds", "1", "--adapters", "3", "--threads", "1",
               "--json", "--work-dir", str(tmp_path), "--stacks-out", str(stacks)])
    assert rc == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    for level in ("plain", "sampled"):
        assert result[level]["replies"] > 0 and result[level]["failed"] == 0
        assert result[level]["server_cpu_ms_per_reply"] > 0
    main_t = result["main_thread"]
    cats = main_t["categories_ms_per_reply"]
    assert sum(cats.values()) == pytest.approx(main_t["sampled_cpu_ms_per_reply"], abs=0.05)
    assert any(c.startswith("forward") and v > 0 for c, v in cats.items())
    assert main_t["samples"] > 100 and 0 < main_t["busy_share"] <= 1.05
    threads = result["threads_ms_per_reply"]
    assert "main (batcher loop)" in threads and "sampler (the profiler itself)" in threads
    assert stacks.read_text().count("\n") >= 1 and "server/scheduling/batcher.py" in stacks.read_text()


def test_bad_options_are_refused_in_one_line(capsys):
    from bench.cpu_profile import main

    assert main(["--robots", "0"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--robots" in err
