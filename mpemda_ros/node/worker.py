"""
The worker thread: plans the newest inputs, one request at a time, and collects garbage.

Plain Python (threading and gc, no rclpy). Callbacks never plan: they store inputs in the
:class:`~mpemda_ros.node.inputs.InputStore` and wake this thread, which hands each request
to :meth:`Pipeline.handle <mpemda_ros.node.planning.Pipeline.handle>` and survives whatever
it raises.

Garbage collection. CPython runs a full (generation 2) collection whenever enough objects
survived the younger ones; each one walks every tracked object, so with the ~65 000
objects of rclpy, numpy, scipy and the message classes it stops the thread that triggered
it for 20-45 ms, in the middle of a plan: a few per 100 updates, the replanning latency's
p95. ``shell.main`` therefore freezes the startup objects (``gc.freeze()``, python/cpython
issue 75739: moved to a permanent generation that collections skip) and sets the third
threshold to :data:`GC_NO_AUTOMATIC_FULL`, so the interpreter never starts a full
collection by itself; this thread runs them where they cost no latency: once it has been
idle :data:`IDLE_GC_AFTER` after a plan, or between two plans at most every
:data:`FULL_GC_PERIOD` when the inputs never leave it idle that long.
"""

import gc
import importlib
import threading
import time

from mpemda_ros.node.inputs import IDLE, InputStore
from mpemda_ros.node.planning import Pipeline

#: The worker runs a full collection once it has been idle this long after a plan (s) ...
IDLE_GC_AFTER = 0.2
#: ... or between two plans when the inputs never left it idle for this long (s).
FULL_GC_PERIOD = 10.0
#: Modules the package imports lazily for start-up time (scipy.spatial: the KD-trees of
#: clouds and meshes in mpemda_ros.scene; scipy.optimize: the refinement), imported by this
#: thread when it is first idle after a plan, so that the first sensor cloud does not pay
#: the import (~0.4 s) in the executor's stream guard, and the first refinement not within
#: its time limit. The key is the setting that needs the module (None: always).
PRELOAD = (('scipy.spatial', None), ('scipy.optimize', 'refine'))

#: Third threshold of gc.set_threshold that keeps the interpreter from full collections
#: (generation 2 would need this many generation-1 collections first).
GC_NO_AUTOMATIC_FULL = 1 << 30


class Worker:
    """
    The planning thread of the node.

    Parameters
    ----------
    store : InputStore
        Where requests come from.
    pipeline : Pipeline
        What answers them.
    name : str
        The thread's name.

    """

    def __init__(self, store: InputStore, pipeline: Pipeline, name: str) -> None:
        self._store = store
        self._pipeline = pipeline
        self.gc_due = False               # a plan ran since the last full collection
        self.full_collections = 0         # run by this worker (tests and diagnostics)
        self._last_full_gc = time.monotonic()
        self.preloaded: set = set()       # the modules of PRELOAD imported so far
        self.thread = threading.Thread(target=self._run, name=name, daemon=True)

    def start(self) -> None:
        """Start the thread."""
        self.thread.start()

    def alive(self) -> bool:
        """Return whether the thread still runs."""
        return self.thread.is_alive()

    def stop(self, timeout: float) -> None:
        """Stop the thread (cancels a running plan) and wait up to ``timeout`` seconds."""
        self._store.stop()
        if self.thread.is_alive() and self.thread is not threading.current_thread():
            self.thread.join(timeout)

    def _run(self) -> None:
        store, pipeline = self._store, self._pipeline
        while True:
            work = store.next_request(IDLE_GC_AFTER if self.gc_due else None)
            if work is None:
                return
            if work is IDLE:
                self.collect_garbage()   # outside the lock: callbacks need not wait
                if len(self.preloaded) < len(PRELOAD):
                    self.preload()
                continue
            kinds, snap = work
            try:
                pipeline.handle(kinds, snap)
            except Exception as error:  # noqa: B902  the worker must survive anything
                if store.stopped:
                    return  # shutting down: publishers may already be gone
                pipeline.report_internal_error(error)
            finally:
                pipeline.flush_log()
                store.finish()
                self.gc_due = True
                if time.monotonic() - self._last_full_gc > FULL_GC_PERIOD:
                    self.collect_garbage()   # never idle: between plans, at most every 10 s

    def preload(self) -> None:
        """Import the lazily imported modules of :data:`PRELOAD` the settings need."""
        settings = self._store.settings
        for module, setting in PRELOAD:
            if module not in self.preloaded and (setting is None or settings.get(setting)):
                importlib.import_module(module)
                self.preloaded.add(module)

    def collect_garbage(self) -> None:
        """Run a full garbage collection (this thread; see the module docstring)."""
        gc.collect()
        self.gc_due = False
        self._last_full_gc = time.monotonic()
        self.full_collections += 1
