"""CANopen / CiA 402 fieldbus protocol layer, transport-agnostic (any python-can Bus).

`cia402` is the drive state machine, `pdo` the hand-packed cyclic frames, `drive` the
emulated CST drive node, `master` the controller-side helper, `profile` the CiA 402
constants both share, `ftsensor` the F/T sensor
frames, `layout` the bus topology with its bus-time model, `dbc` the DBC generator. Every
value on the wire is an integer; SI conversions live in `hil.sensors`, not here.
"""
