"""Progress: a tqdm bar on a terminal, a line every 10 % in a log (no carriage returns)."""

import io
import sys

from tqdm import tqdm

from handbench.core.progress import LogProgress, progress_bar


def test_a_log_gets_a_line_every_ten_percent(capsys):
    with progress_bar(total=40, desc="prepare", unit="frame") as bar:
        assert isinstance(bar, LogProgress)  # pytest's stderr is not a terminal
        for _ in range(40):
            bar.update(1)
    err = capsys.readouterr().err
    assert "\r" not in err
    lines = err.splitlines()
    assert [line.split(" (")[0] for line in lines] == [f"prepare: {p}%" for p in range(10, 101, 10)]
    assert lines[-1].startswith("prepare: 100% (40/40 frame, ")
    assert lines[-1].endswith(" frame/s)")


def test_iterating_and_a_resumed_job(capsys):
    items = list(progress_bar(range(5), desc="epoch 1/2", unit="step"))
    assert items == [0, 1, 2, 3, 4]
    bar = progress_bar(total=10, initial=8, unit="frame")  # 80 % done before: no old lines
    bar.set_postfix(loss="0.5")
    bar.update(2)
    bar.close()
    lines = capsys.readouterr().err.splitlines()
    assert [line.split(" (")[0] for line in lines[:5]] == [
        f"epoch 1/2: {p}%" for p in (20, 40, 60, 80, 100)
    ]
    assert lines[-1].startswith("100% (10/10 frame, ") and lines[-1].endswith(" loss=0.5")


def test_a_terminal_gets_a_bar(monkeypatch):
    class Terminal(io.StringIO):
        def isatty(self):
            return True

    monkeypatch.setattr(sys, "stderr", Terminal())
    bar = progress_bar(total=3, desc="predict", unit="frame")
    assert isinstance(bar, tqdm)
    bar.close()
    assert isinstance(progress_bar(total=3, disable=True), tqdm)
