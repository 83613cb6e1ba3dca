"""Recording: every CAN frame and per-cycle record into MCAP, off the control thread.

- `Recorder` (recorder.py): a preallocated ring shipped by a timer thread to a writer
  process of its own (`writer_process.py`), bounded, crash-safe chunking.
- `open_recording`, `recover` (reader.py): indexed reading of finished files, record-by-
  record recovery of truncated ones with the break offset reported.
- `schemas`: the JSON Schemas and record dataclasses shared by writer and reader.
- `provenance`: package versions, git revision, checksums for the metadata.
See docs/recording.md.
"""

from hil.recording.provenance import attachment_from_file, collect_provenance, file_sha256
from hil.recording.reader import (
    FrameRecord,
    ReadReport,
    RecordedMessage,
    Recording,
    open_recording,
    recover,
)
from hil.recording.recorder import FrameChannel, Recorder, RecorderConfig
from hil.recording.schemas import (
    ControllerCycle,
    Event,
    JointState,
    PlantCycle,
    RecorderStats,
    TaskState,
    Wrench,
)

__all__ = [
    "ControllerCycle",
    "Event",
    "FrameChannel",
    "FrameRecord",
    "JointState",
    "PlantCycle",
    "ReadReport",
    "RecordedMessage",
    "Recorder",
    "RecorderConfig",
    "RecorderStats",
    "Recording",
    "TaskState",
    "Wrench",
    "attachment_from_file",
    "collect_provenance",
    "file_sha256",
    "open_recording",
    "recover",
]
