"""The pipeline's output recorded as plain tuples, for the node tests without DDS."""

from mpemda_ros.node import planning
import numpy as np


class Recorder(planning.Output):
    """Records every call: ('path', path, frame, stamp), ('plan', Plan, frame), ('status', ...)."""

    def __init__(self, store):
        super().__init__(store)
        self.calls = []

    def log(self, level, text):
        self.calls.append(('log', level, text))

    def diagnostics(self, level, message, values):
        self.calls.append(('status', level, message, values))

    def publish_path(self, path, frame_id, stamp_ns):
        self.calls.append(('path', np.array(path), frame_id, stamp_ns))

    def publish_plan(self, plan, frame_id):
        self.calls.append(('plan', plan, frame_id))

    def of(self, kind):
        """Return the calls of one kind, in order."""
        return [c for c in self.calls if c[0] == kind]

    def statuses(self):
        """Return (level, message, values) of every diagnostics call, in order."""
        return [c[1:] for c in self.of('status')]
