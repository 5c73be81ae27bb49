"""Progress lines for jobs that share one output (qsgf experiment's parallel cells)."""

import re

from qsgf.progress import bar


def test_lines_say_the_label_count_elapsed_time_and_eta(capsys):
    b = bar(10, "pretrain qgfs", "Lift__qgfs", initial=2, every=0.0)
    b.update(3)
    b.set_postfix(loss="0.12")
    b.close()
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 2
    assert re.fullmatch(r"Lift__qgfs: pretrain qgfs: 5/10 steps \(50%\), \d+s elapsed, ETA \d+s", lines[0]), lines[0]
    assert lines[1].startswith("Lift__qgfs: pretrain qgfs: 5/10 steps (50%)") and lines[1].endswith(", loss 0.12")


def test_no_output_when_progress_is_off(capsys):
    b = bar(10, "collect", False)
    b.update(10)
    b.close()
    assert capsys.readouterr().err == ""
