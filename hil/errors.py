"""The project's exception tree, in one place.

Drawn after python-can's `can/exceptions.py`: one base class, `HilError`, that every
error the project raises on purpose derives from, and leaf classes that also inherit the
matching builtin so callers can catch either (`HilTimeoutError` is a `TimeoutError`,
`ConfigError` a `ValueError`). The CLI turns any `HilError` into one line naming what
went wrong and what to do, exit code 2.

    HilError
     +-- ConfigError (ValueError)        bad scenario / configuration field
     +-- ModelError (ValueError)         arm model file missing or malformed
     +-- FmuError                        FMU missing, wrong variables, fmi2Error from a call
     +-- FrameError (ValueError)         malformed frame: wrong DLC, unknown ID, bad payload
     |    +-- ProtocolError              valid frame, illegal in the protocol state
     +-- TransportError (OSError)        a bus could not be opened or failed
     +-- HilTimeoutError (TimeoutError)  feedback or a peer did not answer in time
     +-- RecordingError                  MCAP could not be written or read
     |    +-- TruncatedRecordingError    a file ends or breaks mid-record
     +-- SafetyStop                      the controller commanded a safe stop
Outside it, a BaseException like KeyboardInterrupt: Terminated (a supervisor's SIGTERM).
"""

from __future__ import annotations


class HilError(Exception):
    """Base of every error the project raises on purpose."""


class ConfigError(HilError, ValueError):
    """A configuration or scenario value is wrong; the message names the field and the fix."""


class ModelError(HilError, ValueError):
    """The arm model file is missing or is not the arm this project expects."""


class FmuError(HilError):
    """An FMU is missing, lacks a variable the project needs, or an FMI call failed."""


class FrameError(HilError, ValueError):
    """A frame that cannot be decoded: wrong length, unknown ID, bad payload."""


class ProtocolError(FrameError):
    """A well-formed frame that the protocol forbids in the current state."""


class TransportError(HilError, OSError):
    """A bus or session could not be opened, or failed while in use."""


class HilTimeoutError(HilError, TimeoutError):
    """A peer or feedback did not arrive within its deadline."""


class RecordingError(HilError):
    """An MCAP recording could not be written or read."""


class TruncatedRecordingError(RecordingError):
    """A recording ends or is corrupt part-way; `readable_until` says where."""


class Terminated(BaseException):
    """A process was told to stop (the supervisor's SIGTERM), raised by its signal handler
    wherever the process is. Like KeyboardInterrupt it is a BaseException, deliberately
    outside the HilError tree: python-can's SocketCAN send turned an OSError raised there
    (HilTimeoutError is one) into "Failed to transmit: None", and canopen's SDO server logs
    and drops any Exception raised while it serves a request, so the plant went on after a
    SIGTERM it then ignored. The program's top level catches it by name."""


class SafetyStop(HilError):
    """The controller stopped the arm (watchdog, limit, drive fault); the reason is the message."""
