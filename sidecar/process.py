"""How a serving process is set up: ``actprobe serve`` and the benchmarks' servers (the sidecar's
and the bare echo server it is compared with) call ``tune_serving_process`` once what they serve
is loaded, so a reference runs under the same settings as the sidecar.

- A short GIL switch interval (0.2 ms; Python's default is 5 ms). Zenoh delivers samples on its
  own threads, which need the GIL for a (tiny) callback; the serving loop must not starve them
  for 5 ms at a time.
- The start-up heap frozen (``gc.freeze``, after one full collection). The imports, the model
  and the session are some 30,000 objects that live as long as the process; unfrozen, every full
  collection walks them all again on the serving thread. In the throughput benchmark (1,000 to
  2,000 episodes open) a full collection took 11-23 ms, a stall of every robot; frozen, 0.6-0.8 ms
  (docs/performance.md). A frozen object is still freed when its last reference goes. What the
  collector would otherwise find is a start-up object that later becomes part of a garbage cycle:
  that stays, so the leak is bounded by the start-up heap (the collection just before the freeze
  takes the garbage there is then).

``dump_stacks_on_signal`` makes a hung process diagnosable: ``kill -USR1 PID`` writes every
thread's Python stack to stderr (``faulthandler``, which works from the signal itself, so even
while a thread holds the GIL in a C call), and the process goes on serving. The launcher sends it
before it SIGKILLs a sidecar that did not stop within its grace period, so the reason is in the
sidecar's stderr rather than lost with the process.
"""

from __future__ import annotations

import faulthandler
import gc
import signal
import sys

SWITCH_INTERVAL_S = 0.0002
STACK_DUMP_SIGNAL = signal.SIGUSR1


def dump_stacks_on_signal() -> None:
    """On ``STACK_DUMP_SIGNAL``, write every thread's stack to stderr and go on (see the module's
    docstring). Call it early in ``actprobe serve``: a hang during start-up is diagnosable too."""
    if sys.__stderr__ is None:  # no stderr at all: nowhere to write
        return
    # The process's own fd 2, not sys.stderr: faulthandler writes to a descriptor from the signal,
    # and sys.stderr may be replaced by something without one (serve run inside pytest).
    faulthandler.register(STACK_DUMP_SIGNAL, file=sys.__stderr__, all_threads=True, chain=False)


def tune_serving_process() -> None:
    """Set this process up to serve (see the module's docstring). Call it once, after the model
    and the Zenoh session are loaded and before serving; calling it again freezes what has been
    allocated since."""
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    gc.collect()
    gc.freeze()


def gc_state() -> dict:
    """The process's garbage collector as the status document reports it: how many objects are
    frozen (0 means ``tune_serving_process`` was not called) and how many collections of each
    generation have run."""
    return {"frozen_objects": gc.get_freeze_count(), "collections": [g["collections"] for g in gc.get_stats()]}
