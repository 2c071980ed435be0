"""toolbox.progress: bars on a terminal, plain lines in a log (pytest's captured stderr is one)."""
from toolbox.progress import Progress


def test_off_a_terminal_lines_and_status_but_no_redrawn_bar(capsys):
    p = Progress(status=lambda: "status: 3 done", every_s=0.0)
    bar = p.bar(5, "episodes", unit="ep")
    bar.update(3)
    p.say("task 0: done")
    p.tick()
    p.close()
    assert capsys.readouterr().err.splitlines() == ["task 0: done", "status: 3 done"]


def test_disabled_says_nothing_and_a_training_bar_still_logs(capsys):
    quiet = Progress(enabled=False)
    quiet.say("never shown")
    quiet.bar(2, "epoch 1/1", in_logs=True).update(2)
    quiet.close()
    assert capsys.readouterr().err == ""
    logged = Progress()
    logged.bar(2, "epoch 1/1", in_logs=True).update(2)
    logged.close()
    assert "epoch 1/1" in capsys.readouterr().err
