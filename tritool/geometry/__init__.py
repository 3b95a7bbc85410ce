"""Pure geometry: SE(3) and quaternions (se3), pinhole cameras (camera), scene parametrisation (grid).

Conventions (SPEC §1): ego x forward / y left / z up; camera OpenCV x right / y down / z forward;
`T_a_b` maps points expressed in frame b into frame a; pixel centres at integer coordinates.
"""
