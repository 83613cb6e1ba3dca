"""The plant: the arm FMU (`fmu`), the pure-Python reference plant (`pyplant`), building
the one a scenario asks for (`factory`), the contact environment at a time
(`environment`), and the plant node (`node`) that emulates the CiA 402 drives and the
F/T sensor around it on any bus. No controller code is imported here.
"""
