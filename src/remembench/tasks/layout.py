"""Shared kitchen layout for the tasks: where the counter and its fixtures sit relative to the parked robot.

The robot base is at the world origin facing +x. The counter front edge is 0.35 m ahead, so a
parked arm reaches the whole strip x in [0.45, 0.80], y in [-0.35, 0.35] at counter height.
"""

COUNTER_X = (0.36, 1.00)
COUNTER_Y = (-1.2, 1.2)
TOP_Z = 0.90
