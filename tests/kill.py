"""SIGKILL a training subprocess once it has got far enough (tests of resume after a kill)."""

import os
import signal
import time


def sigkill_when(proc, ready, timeout: float) -> bytes:
    """Poll `ready()` every 20 ms until it is true (or `timeout` s pass, or proc exits), then
    SIGKILL proc; returns its stderr and asserts it died of the kill."""
    try:
        deadline = time.time() + timeout
        while time.time() < deadline and proc.poll() is None:
            if ready():
                break
            time.sleep(0.02)
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        _, err = proc.communicate(timeout=30)
    assert proc.returncode == -signal.SIGKILL, err.decode()[-2000:]
    return err
