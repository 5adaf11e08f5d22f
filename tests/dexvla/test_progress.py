"""Progress of collection and evaluation: a bar on a terminal (a real pseudo-terminal here), plain lines with
counts and rate elsewhere (a log file), nothing when off."""

from __future__ import annotations

import fcntl
import io
import os
import pty
import select
import struct
import termios
import time

from dexvla.progress import Progress


def test_off_a_terminal_it_writes_plain_lines_with_counts_and_rate():
    log = io.StringIO()  # what a log file, nohup or a SLURM job's output is: not a terminal
    with Progress("collect pick_cube", 10, initial=2, stream=log, every_s=0.2) as p:
        p.update(1, "3 written, 0 failed")  # the first one: a line at once
        p.update(1, "4 written, 0 failed")  # within the interval: none
        time.sleep(0.25)
        p.update(1, "5 written, 0 failed")  # the interval passed: a line
        p.update(5, "10 written, 0 failed")  # the end: a line
    lines = log.getvalue().splitlines()
    assert lines[0] == "collect pick_cube: 2/10 episodes done, 8 to run"
    assert lines[1].startswith("collect pick_cube: 3/10 episodes (3 written, 0 failed), ")
    assert ", about " in lines[1] and lines[1].endswith(" left") and lines[-1].endswith("episodes/min")  # done
    assert [ln.split(":")[1].split()[0] for ln in lines[1:]] == ["3/10", "5/10", "10/10"]
    assert all("episodes/min" in ln for ln in lines[1:]) and "\r" not in log.getvalue()
    quiet = io.StringIO()
    with Progress("eval demo", 3, stream=quiet, enabled=False) as p:
        p.update(3)
    assert quiet.getvalue() == ""


def test_on_a_terminal_it_draws_a_bar():
    master, replica = pty.openpty()
    fcntl.ioctl(replica, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 100, 0, 0))  # a 100-column terminal
    try:
        with os.fdopen(replica, "w", closefd=False) as tty:
            assert tty.isatty()
            with Progress("eval demo", 4, stream=tty) as p:
                p.update(1, "success 1/1")
            tty.flush()
        drawn = ""
        while select.select([master], [], [], 0.5)[0]:
            drawn += os.read(master, 65536).decode(errors="replace")
    finally:
        os.close(master)
        os.close(replica)
    assert "\r" in drawn and "eval demo" in drawn and "1/4" in drawn and "success 1/1" in drawn
    assert "episodes done" not in drawn  # no log lines on a terminal
