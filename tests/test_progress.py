"""Progress lines for jobs that share one output (qsgf experiment's parallel cells)."""

import re

from qsgf.progress import bar


def test_lines_say_the_label_count_elapsed_time_and_eta(capsys):
    b = bar(10, "pretrain qgfs", "Lift__qgfs", initial=2, every=0.0)
    b.update(3)
    b.set_postfix(loss="0.12")
    b.close()
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 3  # every = 0: the update, the postfix and the close each write one
    assert re.fullmatch(r"Lift__qgfs: pretrain qgfs: 5/10 steps \(50%\), \d+s elapsed, ETA \d+s", lines[0]), lines[0]
    assert all(line.startswith("Lift__qgfs: pretrain qgfs: 5/10 steps (50%)") and line.endswith(", loss 0.12") for line in lines[1:])


def test_no_output_when_progress_is_off(capsys):
    b = bar(10, "collect", False)
    b.update(10)
    b.close()
    assert capsys.readouterr().err == ""


def test_a_bar_off_a_terminal_is_plain_lines(capsys):
    """progress=True where stderr is no terminal (a log, a pipe; capsys here): plain lines, no
    carriage returns or cursor codes; set_postfix alone writes a line once `every` has passed."""
    b = bar(4, "evaluation", True, unit="episode", every=0.0)
    b.update(1)
    b.set_postfix(success="1.00", step=50)
    b.close()
    err = capsys.readouterr().err
    assert "\r" not in err and "\x1b" not in err
    lines = err.strip().splitlines()
    assert lines[0].startswith("evaluation: 1/4 episodes (25%)") and lines[1].endswith(", success 1.00, step 50")
