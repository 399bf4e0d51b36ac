"""The thesis robot (Missouri S&T's car-like robot, thesis section 4 and Table 1): the one
place its constants are written. The controllers' nominal model, the plant, the filter,
the encoder driver and the robot's configuration take their defaults from here; a robot's
own config file or a scenario's ``[plant]`` says otherwise where it differs.
"""

MASS_KG = 7.0
LENGTH_M = 0.790575                 # L, axle to axle (31.125 in); the CG sits at L/2
WHEEL_RADIUS_M = 0.142875           # drive wheel (5.625 in)
STEER_TAU_S = 0.25                  # steering lag, eq (23)
STEER_LIMIT_RAD = 0.6
STEER_RATE_LIMIT_RADPS = 8.0        # the servo's slew (0.13 s/60 deg)
DRIVE_TORQUE_LIMIT_N_M = 100.0
# from a command to the wheels: an R/C servo reads its pulse once per 20 ms frame (10 ms on
# average); measure the robot's own at commissioning (a steering step, the yaw rate's answer)
ACTUATION_LATENCY_S = 0.01

# the friction forces of the thesis's simulations (section 7): the plant's, and the SDRE
# designs' nominal values
FRICTION_REAR_N = 10.0              # F_uR
FRICTION_FRONT_N = 20.0             # F_uF
FRICTION_LATERAL_N = 30.0           # F_w
