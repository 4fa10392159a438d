"""Rerun recordings of runs (the only package that imports rerun) and checks on them.

``schema`` names every entity path and timeline; ``Recorder`` writes ``run.rrd``; ``read_trace``
rebuilds the Trace from a recording and ``check_recording`` recomputes its verdict.
"""

from .check import check_main, check_recording
from .reader import RecordingError, read_trace

__all__ = ["RecordingError", "check_main", "check_recording", "read_trace"]
