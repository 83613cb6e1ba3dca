"""The plant process's runtime: the arm FMU (`fmu`), the pure-Python reference plant
(`pyplant`) and the plant node (`node`) that emulates the CiA 402 drives and the F/T sensor
around them on any bus. No controller code is imported here.
"""
