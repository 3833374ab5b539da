"""What the user sees on stderr around progress bars: log lines on their own line above a bar."""

import io
import logging
import re
import sys

from tqdm import tqdm

from racon_warp.cli.main import _StderrHandler


def test_log_lines_go_above_a_running_progress_bar(monkeypatch):
    """A log line written while a bar is on screen is a line of its own (not glued to the end of
    the bar, as ``...5/5 [...]racon: checkpoint ...`` was), and the bar is drawn again after it."""
    err = io.StringIO()
    monkeypatch.setattr(sys, "stderr", err)
    handler = _StderrHandler()
    handler.setFormatter(logging.Formatter("racon: %(message)s"))
    log = logging.getLogger("racon_warp.test_console")
    log.addHandler(handler)
    monkeypatch.setattr(log, "propagate", False)
    monkeypatch.setattr(log, "level", logging.INFO)
    try:
        bar = tqdm(total=5, desc="train", file=sys.stderr)
        bar.update(5)
        log.info("checkpoint runs/tour/model_last.pt (iteration 5)")
        drawn_before = err.getvalue().count("5/5")
        bar.close()
    finally:
        log.removeHandler(handler)
    text = err.getvalue()
    assert "racon: checkpoint runs/tour/model_last.pt (iteration 5)" in re.split(r"[\r\n]", text), text
    assert text.count("5/5") > drawn_before  # redrawn below the line
