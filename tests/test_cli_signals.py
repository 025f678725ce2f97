"""SIGINT and SIGTERM, in a real process, at any moment of a command: during its imports, during the
run with worker processes: status 130 / 143, one line on stderr, the workers ended (no orphan, no
leaked semaphore), no partial output file.  The signal is sent once the process shows (on stderr)
that it reached the stage under test: never after a fixed sleep."""
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from vservo import cli
from vservo.cli import main

#: Lines of `-v` logging and of `python -X importtime`: everything else on stderr is the command's own.
LOG_MARKS = (" INFO ", " DEBUG ", " WARNING ", "import time:")
WAIT = 300.0  # s: the most a stage may take to be reached on a loaded machine (a failure, not a pace)


class Command:
    """`python -m vservo.cli ARGV` with stderr read by a thread; `wait_for(pattern)` blocks until a
    stderr line matches `pattern`."""

    def __init__(self, argv, python_flags=(), cwd=None):
        self.lines: list[str] = []
        self._changed = threading.Condition()
        self.process = subprocess.Popen([sys.executable, *python_flags, "-m", "vservo.cli", *argv], cwd=cwd,
                                        stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                        text=True, start_new_session=True)  # its own group, as in a terminal
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self):
        for line in self.process.stderr:
            with self._changed:
                self.lines.append(line.rstrip("\n"))
                self._changed.notify_all()
        with self._changed:
            self.lines.append(None)  # end of stderr
            self._changed.notify_all()

    def wait_for(self, pattern: str) -> None:
        """Until a stderr line matches the regular expression `pattern` (AssertionError if stderr ends
        first, or after WAIT s; the process is then killed)."""
        with self._changed:
            found = self._changed.wait_for(
                lambda: any(line is None or re.search(pattern, line) for line in self.lines), WAIT)
            if not found or None in self.lines:
                self.process.kill()
                raise AssertionError(f"{pattern!r} never appeared on stderr: {self.lines[-20:]}")

    def stop(self, signum: int, group: bool = False) -> tuple[int, list[str]]:
        """Send `signum` (to the whole process group with `group`, as a terminal's Ctrl-C does); the
        exit status and the stderr lines that are not logging."""
        if group:
            os.killpg(self.process.pid, signum)
        else:
            self.process.send_signal(signum)
        status = self.process.wait(WAIT)
        self._reader.join(WAIT)
        own = [line for line in self.lines if line is not None and not any(m in line for m in LOG_MARKS)]
        return status, own


def children(pid: int) -> list[int]:
    """The processes whose parent is `pid` (from /proc)."""
    found = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text()
            except OSError:
                continue
            if int(stat.rpartition(")")[2].split()[1]) == pid:
                found.append(int(entry.name))
    return found


def alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()[0]
    except OSError:
        return False
    return state != "Z"


def wait_gone(pids, timeout=WAIT) -> list[int]:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        left = [p for p in pids if alive(p)]
        if not left:
            return []
        time.sleep(0.05)  # polling for an exit (bounded by the deadline), not a wait for a stage
    return [p for p in pids if alive(p)]


TRAIN = ["train", "--points", "2000000", "--steps", "5", "--zones", "2,3,2,3,2", "--fit-postures", "20000",
         "--validation", "50"]


@pytest.mark.parametrize("signum, status, word", [(signal.SIGINT, 130, "interrupted"),
                                                  (signal.SIGTERM, 143, "terminated")])
def test_a_signal_during_the_imports_of_a_run_is_one_line(tmp_path, signum, status, word):
    # -X importtime prints a line as each module finishes importing: numpy's first submodules mean
    # the command's run has started importing its work (the parser imports no numpy).
    command = Command([*TRAIN, "--out", str(tmp_path / "c.npz")], python_flags=("-X", "importtime"))
    command.wait_for(r"\|\s+numpy\.")
    got, own = command.stop(signum)
    assert (got, own) == (status, [f"vservo train: {word}"])
    assert not (tmp_path / "c.npz").exists()


def test_sigint_while_a_command_module_is_imported_by_the_parser_is_one_line():
    # emulate-powercube's module imports numpy, numba and python-can when its name is parsed.
    command = Command(["emulate-powercube", "--interface", "virtual", "--channel", f"sig{os.getpid()}"],
                      python_flags=("-X", "importtime"))
    command.wait_for(r"\|\s+numpy\.")
    got, own = command.stop(signal.SIGINT)
    assert got == 130 and len(own) == 1 and own[0].endswith(": interrupted"), own


@pytest.mark.parametrize("argv, marker, signum, status, word", [  # each command once, each signal once
    ([*TRAIN, "--workers", "2"], "running on 2 local processes", signal.SIGTERM, 143, "terminated"),
    (["evaluate", "--pairs", "100000", "--steps", "50", "--workers", "2"], "running on 2 local processes",
     signal.SIGINT, 130, "interrupted"),
], ids=["train-SIGTERM", "evaluate-SIGINT"])
def test_a_signal_ends_the_run_and_its_workers(tmp_path, argv, marker, signum, status, word):
    out = ["--out", str(tmp_path / "c.npz")] if argv[0] == "train" else []
    command = Command(["-v", *argv, *out])
    command.wait_for(marker)
    workers = children(command.process.pid)
    assert workers, "no worker process to watch"
    got, own = command.stop(signum)
    assert (got, own) == (status, [f"vservo {argv[0]}: {word}"])  # no traceback, no leaked-semaphore warning
    assert wait_gone(workers) == []
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("marker", ["SNAC: "])  # while the workers start (running ones: the test above)
def test_ctrl_c_to_the_process_group_while_workers_start_or_run_is_one_line(tmp_path, marker):
    command = Command(["-v", *TRAIN, "--workers", "2", "--out", str(tmp_path / "c.npz")])
    command.wait_for(marker)  # "SNAC: " is logged just before the pool starts its workers
    workers = children(command.process.pid)
    got, own = command.stop(signal.SIGINT, group=True)
    assert (got, own) == (130, ["vservo train: interrupted"])  # no worker's KeyboardInterrupt or EOFError
    assert wait_gone(workers) == []
    assert list(tmp_path.iterdir()) == []


def test_a_stop_while_the_output_is_written_leaves_no_partial_file(capsys, tmp_path, monkeypatch):
    out = tmp_path / "c.npz"

    def stopped_while_saving(self, path):
        Path(path).write_bytes(b"PK half an archive")
        raise cli.Stopped(signal.SIGTERM)
    monkeypatch.setattr("vservo.resolution.critic.FuzzyCritic.save", stopped_while_saving)
    monkeypatch.setattr("vservo.resolution.snac.uncompiled_kernels", lambda: [])  # a fresh cache adds its notice
    status = main(["train", "--out", str(out), "--points", "200", "--steps", "2", "--zones", "2", "--premises",
                   "position", "--validation", "0"])
    err = capsys.readouterr().err.strip().splitlines()
    assert status == 143 and err == [f"vservo train: terminated (removed the incomplete {out})"]
    assert not out.exists()
