"""The in-process closed loop (`closed_loop`): the control loop over the plant as hardware
(`plant_hw`), no bus. It is the reference every transport must reproduce bit for bit in
lock-step.
"""
