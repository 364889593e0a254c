"""The robot service: autonomy workflow, visual servoing, MPC and safety supervisor for the needle robot.

``services.robot.logic`` holds the control logic as plain classes driven by explicit, time-stamped
inputs (no I/O, no wall clock), so the same objects run in the real-time Zenoh service and in the
lockstep simulation.  The service shell (``services.robot.service``) only converts bus messages
to and from the logic's dataclasses.
"""
