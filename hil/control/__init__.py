"""The controller process's runtime: the controller node (`node`: CANopen master, safety,
the cyclic loop) and real-time process set-up and pacing (`rt`). The control laws
themselves live in the top-level `controller` package and stay pure.
"""
