"""vtcm_jax.cli.common.progress_bar: a live bar on a terminal, whole lines in a log file."""

from __future__ import annotations

import io
import sys
import time

from tqdm import tqdm

from vtcm_jax.cli import common


class _Terminal(io.StringIO):
    def isatty(self):
        return True


def _run(stream, monkeypatch, n=4, pause=0.0):
    monkeypatch.setattr(sys, "stderr", stream)
    with common.progress_bar(total=n, desc="fit", unit="cloud") as bar:
        for i in range(n):
            time.sleep(pause)
            bar.update()
            if i == 1:
                tqdm.write("vtcm: error: b.xyz is not a cloud", file=sys.stderr)
    return stream.getvalue()


def test_log_file_gets_whole_lines_at_most_every_interval(monkeypatch):
    # 2,000 updates at once: the first and the last state only, each a line of its own
    text = _run(io.StringIO(), monkeypatch, n=2000)
    lines = text.splitlines()
    assert "\r" not in text and text.endswith("\n")
    assert [ln.split("|")[0] for ln in lines] == ["fit:   0%", "vtcm: error: b.xyz is not a "
                                                  "cloud", "fit: 100%"], text
    # with a short interval every update past it is a line
    monkeypatch.setattr(common, "LOG_INTERVAL_S", 0.02)
    lines = _run(io.StringIO(), monkeypatch, n=4, pause=0.05).splitlines()
    assert sum(ln.startswith("fit:") for ln in lines) >= 4
    assert "vtcm: error: b.xyz is not a cloud" in lines


def test_terminal_gets_the_live_bar(monkeypatch):
    text = _run(_Terminal(), monkeypatch, n=2000)
    assert "\r" in text and "100%" in text


def test_log_file_gets_one_final_line_and_the_stages(monkeypatch):
    # the last update is written (past the interval); closing a little later adds no second
    # 100 % line with a new time, and a stage shown as the bar's postfix is a line of its own
    monkeypatch.setattr(common, "LOG_INTERVAL_S", 0.02)
    stream = io.StringIO()
    monkeypatch.setattr(sys, "stderr", stream)
    with common.progress_bar(total=3, desc="push", unit="obj") as bar:
        bar.set_postfix_str("compiling")
        time.sleep(0.05)
        bar.update(3)
        time.sleep(1.1)  # the elapsed time shown would change
    lines = stream.getvalue().splitlines()
    assert [ln.split("|")[0] for ln in lines] == ["push:   0%", "push:   0%", "push: 100%"], lines
    assert "compiling" in lines[1] and "3/3" in lines[2]


def test_log_bar_is_left_alone_by_tqdm_monitor(monkeypatch):
    # tqdm's monitor thread redraws a bar whose miniters exceed 1 once maxinterval has passed;
    # a log bar keeps miniters at 1 after a burst of updates, so a finished bar is not redrawn
    monkeypatch.setattr(common, "LOG_INTERVAL_S", 0.02)
    monkeypatch.setattr(sys, "stderr", io.StringIO())
    with common.progress_bar(total=30, desc="push") as bar:
        time.sleep(0.05)
        bar.update(30)
        assert bar.miniters == 1
