"""The command's end of process (cli._end_process): os._exit after the atexit handlers and flushed streams, so
nothing printed or registered is lost, and the exit status is main's."""
import os
import subprocess
import sys

import pytest

from kinecal.studies.cli import main

SCRIPT = """
import atexit, sys
from kinecal.studies.cli import main
atexit.register(lambda: print("handler ran", flush=False))
sys.argv = ["kinecal"] + sys.argv[1:]
sys.exit(main())
"""


def _run(*argv):
    env = {k: v for k, v in os.environ.items() if k != "PYTHONUNBUFFERED"}  # stdout block-buffered, as in a pipe
    return subprocess.run([sys.executable, "-c", SCRIPT, *argv], capture_output=True, text=True, timeout=120,
                          env=env)


def test_the_command_ends_with_its_output_and_atexit_handlers(capsys):
    assert main(["data"]) == 0  # argv given: main returns (the in-process reference)
    expected = capsys.readouterr().out
    p = _run("data")  # argv from sys.argv: the command's own end of process
    assert p.returncode == 0, p.stderr
    # stdout is a pipe here, block-buffered: without the explicit flush before os._exit it would be lost
    assert p.stdout == expected + "handler ran\n"


def test_the_exit_status_is_mains():
    p = _run("data", "no-such-set")
    assert p.returncode == 2 and p.stderr.startswith("kinecal: error:") and p.stdout == "handler ran\n"


def test_ctrl_c_is_one_line_death_by_sigint_and_no_result(tmp_path):
    """SIGINT to `kinecal calibrate --cv` (its process group, as a terminal's Ctrl-C) once the job has printed its
    first line: `kinecal: error: interrupted` and no traceback on stderr, then the process dies by SIGINT (as Python
    does on an unhandled KeyboardInterrupt: a shell's loop then stops too), no result.json, and no process of the
    job's group left (fold workers, figure worker). The child gets SIGINT's default disposition whatever this
    process's is (a test runner's worker may ignore it, and an ignored SIGINT is inherited)."""
    import signal
    import time

    out = tmp_path / "run"
    p = subprocess.Popen([sys.executable, "-m", "kinecal.studies.cli", "calibrate", "--poses", "3000", "--cv", "10",
                          "--prior", "auto", "--out", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True, start_new_session=True,
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    first = p.stdout.readline()
    assert first.startswith("kinecal calibrate:"), first
    time.sleep(0.3)
    os.killpg(p.pid, signal.SIGINT)
    stdout, stderr = p.communicate(timeout=60)
    assert p.returncode == -signal.SIGINT, (p.returncode, stdout, stderr)
    assert "kinecal: error: interrupted" in stderr and "Traceback" not in stderr, stderr
    assert not (out / "result.json").exists()
    for _ in range(100):  # (its fold workers are reaped before it exits; allow a loaded machine 10 s)
        try:
            os.killpg(p.pid, 0)
        except ProcessLookupError:
            break
        time.sleep(0.1)
    else:
        left = subprocess.run(["ps", "-o", "pid,stat,args", "-g", str(p.pid)], capture_output=True, text=True).stdout
        pytest.fail(f"processes of the job's group still running 10 s after it exited:\n{left}")


def test_ctrl_c_in_process_returns_130(monkeypatch, capsys):
    """A caller passing argv gets 130 (128 + SIGINT) back and the one line, and its process lives on."""
    from kinecal.studies import cli

    def interrupted(argv, worker):
        raise KeyboardInterrupt

    monkeypatch.setattr(cli, "_main", interrupted)
    assert main(["data"]) == 130
    assert capsys.readouterr().err == "kinecal: error: interrupted\n"


@pytest.mark.parametrize("then", ["fails", "raises", "saves"])
def test_a_ctrl_c_a_library_swallowed_is_still_the_users_interrupt(monkeypatch, capsys, tmp_path, then):
    """CasADi turns a KeyboardInterrupt raised in a Python callback into a failed evaluation or a RuntimeError (found
    by the suite: a Ctrl-C during an Ipopt solve gave 'the solve did not converge', one during an Ipopt instance's
    construction a CasADi error). The command line notes the SIGINT itself: whatever the job then returns or raises
    is 'interrupted', and a Calibration is not saved as a result after it."""
    import signal

    from kinecal.studies import cli

    def swallowing(argv, worker):
        try:
            os.kill(os.getpid(), signal.SIGINT)  # (Python's handler runs at the next bytecode: here)
            for _ in range(1000):
                pass
        except KeyboardInterrupt:  # what CasADi does with it
            pass
        if then == "raises":
            raise RuntimeError("Error in Call::ad_reverse for 'kc_f' [CallbackInternal]: KeyboardInterrupt")
        if then == "saves":
            from kinecal.studies.calibration import calibrate

            calibrate(poses=12, holdout=0).save(str(tmp_path))  # (a result, were it not for the interrupt)
        return 3  # a failed solve

    monkeypatch.setattr(cli, "_main", swallowing)
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    assert cli.main(["calibrate"]) == 130
    assert capsys.readouterr().err.endswith("kinecal: error: interrupted\n")
    assert not (tmp_path / "result.json").exists()
    assert (tmp_path / "parameters.csv").exists() == (then == "saves")  # (the save ran, up to result.json)
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # put back for a caller passing argv
