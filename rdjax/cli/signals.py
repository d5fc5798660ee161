"""How a command stops when it is told to: SIGINT or SIGTERM ends any rdjax command at once,
with exit code 130 / 143, one line on stderr, and no partial output.

A watchdog thread, woken by the signal itself (``signal.set_wakeup_fd``; the Python-level
handler does nothing), prints the line, undoes what this process has not finished writing
(``rdjax.io.abandon_unfinished``: temporary files and folders removed, a folder being
replaced put back, the workdir lock released) and ends the process with ``os._exit``.
Everything rdjax writes goes through those atomic writers, so what is left is exactly the
complete outputs written before the signal: a resumable stage keeps its finished chunks and
checkpoints, and a rerun of the same command resumes.

Why not the usual KeyboardInterrupt in the main thread:

- the main thread sees a signal only between Python bytecodes, and a jitted computation
  holds it until the computation returns (seconds, for a data chunk or an evaluation batch);
- raised at an arbitrary bytecode, it surfaced inside the import machinery (an ImportError
  from numpy, exit 1) and inside a gc callback, where Python ignores it;
- the interpreter's normal teardown, run while XLA's threads still execute work queued by
  asynchronous dispatch, crashed with a segmentation fault (jaxlib 0.10.2 on the CPU, 4 of 5
  interrupted evaluations).

A KeyboardInterrupt that does reach ``main`` (a library caller's, in-process) is still
reported with the same line and code by :func:`report`.
"""

from __future__ import annotations

import os
import signal
import socket
import sys
import threading

_NAMES = {signal.SIGINT: "SIGINT", signal.SIGTERM: "SIGTERM"}

_state: dict = {"command": None}
_say_lock = threading.Lock()


def set_command(name: str) -> None:
    """The command being run (named in the line an interruption prints)."""
    _state["command"] = name


def _line(signum: int) -> str:
    who = " ".join(filter(None, ("rdjax", _state["command"])))
    tq = sys.modules.get("tqdm")  # an open bar leaves its line without a newline
    bar = tq is not None and bool(getattr(getattr(tq, "tqdm", None), "_instances", None))
    lead = "\n" if bar or sys.stderr.isatty() else ""
    return f"{lead}{who}: interrupted ({_NAMES.get(signum, signum)})\n"


def report(signum: int = signal.SIGINT) -> int:
    """Print the one line for an interruption and return its exit code (128 + signum)."""
    with _say_lock:
        sys.stderr.write(_line(signum))
        sys.stderr.flush()
    return 128 + signum


def _watchdog(sock: socket.socket, abandon_unfinished) -> None:
    # imports nothing: a second thread importing while the main thread imports the same
    # extension module (numpy) made the main thread's import fail
    got = b""
    while not got:
        try:
            got = sock.recv(64)
        except InterruptedError:
            continue
        except OSError:
            return
    signum = got[0]
    line = _line(signum).encode()
    with _say_lock:  # the last line: what the main thread prints from now on goes nowhere
        for f in (sys.stdout, sys.stderr):
            try:
                f.flush()
            except Exception:  # a closed pipe: nothing more to say
                pass
        sys.stdout = sys.stderr = open(os.devnull, "w")
        try:
            os.write(2, line)
        except OSError:
            pass
    abandon_unfinished()
    os._exit(128 + signum)


def _noop(signum, frame):  # the signal is handled by the watchdog
    return None


def install() -> None:
    """Handle SIGINT and SIGTERM as above (call from the main thread, once per process)."""
    r, w = socket.socketpair()
    w.setblocking(False)
    _state["sockets"] = (r, w)  # open for the life of the process
    signal.set_wakeup_fd(w.fileno(), warn_on_full_buffer=False)
    for s in _NAMES:
        signal.signal(s, _noop)
    # a signal from here on waits in the socket until the watchdog reads it
    from rdjax.io import abandon_unfinished  # in this thread (see _watchdog)

    threading.Thread(target=_watchdog, args=(r, abandon_unfinished), name="rdjax-signals",
                     daemon=True).start()

