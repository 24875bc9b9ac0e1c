"""Plant simulator speaking the robot's CAN protocol (IMU + drive nodes), fault injection.

``plant`` (physics, drives, sensors; pure), ``nodes`` (:class:`SimulatedRobot` on a bus),
``faults`` (fault kinds, parsing). See README "Simulator" and docs/ARCHITECTURE.md.
"""
