"""A child process of a tool (the fuzzer's target, the bench's companion and UDP echo):
started from the project root, its stderr in a file (or discarded), stopped with
SIGTERM and, when it does not exit within a timeout, SIGKILL."""
from __future__ import annotations

import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


class Child:
    def __init__(self, argv: list[str], err_path: Path | None = None,
                 stdout=subprocess.DEVNULL, **popen):
        self.err_path = err_path
        self._err = err_path.open("w") if err_path is not None else None
        self.proc = subprocess.Popen(argv, cwd=ROOT, stdout=stdout,
                                  stderr=self._err or subprocess.DEVNULL, **popen)

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self, timeout_s: float = 10.0) -> int | None:
        """SIGTERM if it still runs, SIGKILL after timeout_s; its exit status."""
        if self.alive():
            self.proc.terminate()
        try:
            rc = self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            rc = self.proc.wait(timeout=timeout_s)
        for fh in (self._err, self.proc.stdout):
            if fh is not None:
                fh.close()
        return rc

    def stderr(self) -> str:
        try:
            return self.err_path.read_text(errors="replace") if self.err_path else ""
        except OSError:
            return ""
