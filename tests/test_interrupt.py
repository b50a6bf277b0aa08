"""common/interrupt.py: the first Ctrl-C asks the run to stop, a second stops it; processes
started without SIGINT outlive a Ctrl-C (their starter stops them)."""
import os
import signal
import subprocess
import sys
import time

import pytest

from processes import running
from common.interrupt import StopRequest, interrupts_deferred, signals_ignored


@pytest.fixture(autouse=True)
def _python_sigint(python_sigint):
    """Every test here sends itself signals (conftest's python_sigint)."""


def test_the_first_ctrl_c_is_a_request_and_the_second_stops(capsys):
    with StopRequest() as stop:
        os.kill(os.getpid(), signal.SIGINT)
        assert stop.requested
        assert "the run stops after this step and saves it" in capsys.readouterr().err
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGINT)
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler   # restored


def test_train_py_turns_sigterm_into_its_ctrl_c_path():
    from common.interrupt import sigterm_as_interrupt
    sigterm_as_interrupt()
    with pytest.raises(KeyboardInterrupt):
        os.kill(os.getpid(), signal.SIGTERM)


def test_a_signal_the_process_was_started_ignoring_stays_ignored():
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    with StopRequest() as stop:
        os.kill(os.getpid(), signal.SIGINT)
        assert not stop.requested and signal.getsignal(signal.SIGINT) is signal.SIG_IGN


def test_a_sigterm_is_a_stop_request_too():
    before = signal.getsignal(signal.SIGTERM)
    with StopRequest() as stop:
        os.kill(os.getpid(), signal.SIGTERM)
        assert stop.requested
    assert signal.getsignal(signal.SIGTERM) is before


def test_deferred_interrupts_are_noted_and_left_to_the_caller():
    before = signal.getsignal(signal.SIGTERM)
    with interrupts_deferred() as stop:
        os.kill(os.getpid(), signal.SIGINT)
        os.kill(os.getpid(), signal.SIGTERM)
        assert stop.requested                       # and nothing raised inside
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    assert signal.getsignal(signal.SIGTERM) is before
    with interrupts_deferred() as quiet:
        pass
    assert not quiet.requested


def test_a_stop_request_that_is_off_leaves_ctrl_c_alone():
    with StopRequest(enabled=False) as stop:
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGINT)
    assert not stop.requested


def test_a_process_started_without_sigint_outlives_a_ctrl_c():
    """As the data workers: a spawned Python inherits the ignored signal across exec."""
    code = "import time; print('up', flush=True); time.sleep(30)"
    with signals_ignored():
        child = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    try:
        assert child.stdout.readline() == "up\n"          # Python is up, its handlers set
        child.send_signal(signal.SIGINT)
        time.sleep(0.5)
        assert child.poll() is None
    finally:
        child.kill()
        child.wait(timeout=10)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="prctl is Linux's")
def test_a_worker_that_left_the_group_dies_with_a_trainer_killed_outright(tmp_path):
    """kill -9 (or the OOM killer) on the trainer left its pair worker, in a process group of
    its own, alive and orphaned for minutes."""
    pid_file = tmp_path / "child.pid"
    child = ("import os, sys, time; from common.interrupt import die_with_parent, "
             "leave_process_group; leave_process_group(); die_with_parent(); "
             f"open({str(pid_file)!r}, 'w').write(str(os.getpid())); time.sleep(60)")
    parent = (f"import subprocess, sys, time; subprocess.Popen([sys.executable, '-c', {child!r}]);"
              " time.sleep(60)")
    trainer = subprocess.Popen([sys.executable, "-c", parent], cwd=os.path.dirname(
        os.path.dirname(os.path.abspath(__file__))))
    deadline = time.monotonic() + 30
    while not (pid_file.exists() and pid_file.read_text()) and time.monotonic() < deadline:
        time.sleep(0.05)
    worker = int(pid_file.read_text())
    trainer.kill()
    trainer.wait()
    deadline = time.monotonic() + 10
    while running(worker) and time.monotonic() < deadline:
        time.sleep(0.05)
    alive = running(worker)
    if alive:
        os.kill(worker, signal.SIGKILL)
    assert not alive

