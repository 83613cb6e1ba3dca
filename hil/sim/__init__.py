"""The in-process closed loop (`closed_loop`): plant and controller in one process, no bus.
It is the reference that every transport must reproduce bit for bit in lock-step.
"""
