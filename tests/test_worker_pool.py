"""sim_client.worker_pool: the JSON-lines subprocess pool behind tail-demos, tail-sim run
and the trainer's simulation evaluations."""
import sys

from sim_client.worker_pool import WorkerPool

# a worker that says it is ready, answers each job with its double, chatters, and exits on EOF
ECHO = """
import json, sys
print("@@t " + json.dumps({"ready": True}), flush=True)
for line in sys.stdin:
    print("some library chatter", flush=True)
    print("@@t " + json.dumps({"double": 2 * json.loads(line)["n"]}), flush=True)
"""


def _events(pool, until_exits: int):
    out, exits = [], 0
    while exits < until_exits:
        event = pool.next_event(timeout=30)
        assert event is not None, "a worker went silent"
        worker, kind, payload = event
        out.append((worker.index, kind, payload))
        exits += kind == "exit"
    return out


def test_messages_chatter_and_exit_arrive_on_one_queue():
    pool = WorkerPool()
    workers = [pool.start([sys.executable, "-c", ECHO], prefix="@@t ") for _ in range(2)]
    for i, w in enumerate(workers):
        w.send({"n": 10 + i})
        w.close_stdin()
    events = _events(pool, until_exits=2)
    for i in range(2):
        mine = [(kind, payload) for index, kind, payload in events if index == i]
        assert mine == [("message", {"ready": True}), ("chatter", "some library chatter"),
                        ("message", {"double": 2 * (10 + i)}), ("exit", None)]
    assert pool.alive() == [] and all(w.proc.returncode == 0 for w in workers)
    workers[0].send({"n": 1})  # a worker that has gone is not an error when sent to


def test_without_a_prefix_every_json_line_is_a_message_and_a_crash_is_an_exit():
    pool = WorkerPool()
    w = pool.start([sys.executable, "-c", "import json; print(json.dumps({'event': 'x'})); print('not json'); "
                    "raise SystemExit(3)"], stdin=False)
    assert [(k, p) for _, k, p in _events(pool, until_exits=1)] == [("message", {"event": "x"}), ("exit", None)]
    assert not w.alive and w.proc.returncode == 3
