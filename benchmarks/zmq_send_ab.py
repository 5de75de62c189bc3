"""The ZeroMQ sends of a block's lines (one message a line, as the contract's
live output and ``Publisher.lines`` send them): pyzmq's send a line from
Python (``Publisher.lines``) against libzmq's ``zmq_send`` called a line from
one compiled loop (numba over ctypes, on the socket pyzmq opened, libzmq the
one pyzmq's wheel ships in ``pyzmq.libs``), alternated in one process over
the same formatted lines (the stream benchmark's shot at 100 kHz, 1,536
running estimates, blocks of 64) to a TCP PUB with a subscriber in a process
of its own that counts what it receives; the stream thread's CPU time a line.
A measurement for a later change, not the library's path.

Usage: python benchmarks/zmq_send_ab.py [PAIRS]
"""

from __future__ import annotations

import ctypes
import glob
import os
import subprocess
import sys
import time

import numpy as np
import zmq
from numba import njit
from stream import SUBSCRIBER, alternated, medians, shot_at, started

from magfilter.stream import Publisher, _Lines

_LIB = ctypes.CDLL(glob.glob(os.path.join(os.path.dirname(zmq.__file__), "..", "pyzmq.libs", "libzmq-*.so*"))[0])
_SEND = _LIB.zmq_send
_SEND.restype = ctypes.c_int
_SEND.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int]


@njit
def send_lines(sock: int, buf: np.ndarray, ends: np.ndarray) -> int:
    """Each line of ``buf`` (ending in a newline at ``ends``) one message without its newline; the failed sends."""
    a, bad, base = 0, 0, buf.ctypes.data
    for i in range(ends.shape[0]):
        if _SEND(sock, base + a, ends[i] - 1 - a, 0) < 0:
            bad += 1
        a = ends[i]
    return bad


def main() -> None:
    pairs = int(sys.argv[1]) if len(sys.argv) > 1 else 12
    shot = shot_at(1e5)
    tr, k = started(shot)
    ests = tr.step_block(shot.time[k:], shot.voltage[k:])
    n = (len(ests) // 64) * 64
    fmt, has, outs = _Lines(), np.ones(64, bool), []
    for a in range(0, n, 64):
        e = ests.take(np.arange(a, a + 64))
        buf, ends, _ = fmt.format(e.time, e.state, e.covariance, has, e.valid, e.time)
        outs.append((buf.copy(), ends.copy()))
    pub = Publisher("tcp://127.0.0.1:0", 0.0)
    sub = subprocess.Popen([sys.executable, "-c", SUBSCRIBER, pub.endpoint], stdout=subprocess.PIPE)
    pub.sock.poll(10000)
    pub.sock.recv()
    handle = pub.sock.underlying
    send_lines(handle, outs[0][0], outs[0][1][:0])               # compiled before the timing
    bad = []

    def python() -> float:
        c0 = time.thread_time()
        for buf, ends in outs:
            pub.lines(buf, ends)
        return (time.thread_time() - c0) / n * 1e6

    def compiled() -> float:
        c0 = time.thread_time()
        for buf, ends in outs:
            bad.append(send_lines(handle, buf, ends))
        return (time.thread_time() - c0) / n * 1e6

    cpu = alternated({"pyzmq, a send a line from Python": python, "zmq_send, a line from one compiled loop": compiled},
                     pairs)
    pub.close()
    got = int(sub.communicate(timeout=120)[0])
    print(f"{n} lines a run, {2 * pairs} runs; failed compiled sends {sum(bad)}; received {got} of {2 * pairs * n}")
    print("\n".join(m.replace("CPU us a sample", "thread CPU us a line") for m in medians(cpu)))
    a, b = cpu.values()
    print(f"median of the pair differences (compiled - Python) {np.median(np.array(b) - np.array(a)):.3f} us a line; "
          f"load {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
