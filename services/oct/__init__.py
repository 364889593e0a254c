"""The OCT service: camera and galvo-scanned OCT acquisition, galvo calibration and tool-tracking B-scans.

``calibration`` (the paper's least-squares galvo fit), ``scan_planner`` (detection -> scan voltages)
and ``volume`` (C-scan slice scheduling) are logic without I/O; ``camera`` is the camera node (hostable
by this service or the inference service), ``service`` the process shell, ``calibrate`` the
``eyesurg calibrate galvo`` command.
"""
