"""Published parameter sets of the Kinova Gen3 7-DOF arm, transcribed as plain numbers.

Sources (numbers are facts, copied digit for digit):

- ``"v12"``: Kinova's ``GEN3-7DOF-VISION_ARM_URDF_V12.urdf`` (ros_kortex, kortex_description).
- ``"novision"``: Kinova's ``GEN3-7DOF-NOVISION_FOR_URDF_ARM_V12.urdf`` (rounded masses,
  bracelet without the vision module).
- ``"menagerie"``: the kortex_description ``gen3_macro.xacro`` values used by MuJoCo Menagerie
  (bracelet 0.5 kg, CoM mirrored in x and y, Iyz flipped). Joint position limits are the V12
  ones, as in Menagerie's ``gen3.xml``.

The URDFs write the joint-origin rotations as ``rpy`` with pi rounded to 3.1416 / 1.5708 and
numerical noise such as ``-1.1102E-16`` in yaw; we store the exact multiples of pi/2 they stand
for (as MuJoCo Menagerie does). Inertia tensors are about the link CoM, in link axes
(all URDF inertial ``rpy`` are zero).
"""

from __future__ import annotations

import math

PI = math.pi
HALF_PI = math.pi / 2

LINK_NAMES = (
    "shoulder_link",
    "half_arm_1_link",
    "half_arm_2_link",
    "forearm_link",
    "spherical_wrist_1_link",
    "spherical_wrist_2_link",
    "bracelet_link",
)
JOINT_NAMES = tuple(f"joint_{i}" for i in range(1, 8))

# Joint i connects LINK_NAMES[i-1] (base_link for i = 1) to LINK_NAMES[i]; origin in the parent.
JOINT_XYZ = (
    (0.0, 0.0, 0.15643),
    (0.0, 0.005375, -0.12838),
    (0.0, -0.21038, -0.006375),
    (0.0, 0.006375, -0.21038),
    (0.0, -0.20843, -0.006375),
    (0.0, 0.00017505, -0.10593),
    (0.0, -0.10593, -0.00017505),
)
JOINT_RPY = (
    (PI, 0.0, 0.0),
    (HALF_PI, 0.0, 0.0),
    (-HALF_PI, 0.0, 0.0),
    (HALF_PI, 0.0, 0.0),
    (-HALF_PI, 0.0, 0.0),
    (HALF_PI, 0.0, 0.0),
    (-HALF_PI, 0.0, 0.0),
)
# Fixed joint "end_effector": bracelet_link -> end_effector_link (the tool flange).
TOOL_XYZ = (0.0, 0.0, -0.0615250000000001)
TOOL_RPY = (PI, 0.0, 0.0)

# Limits (URDF <limit>): continuous joints have no position limit.
Q_LOWER = (-math.inf, -2.24, -math.inf, -2.57, -math.inf, -2.09, -math.inf)
Q_UPPER = (math.inf, 2.24, math.inf, 2.57, math.inf, 2.09, math.inf)
QD_MAX = (1.3963, 1.3963, 1.3963, 1.3963, 1.2218, 1.2218, 1.2218)
TAU_MAX = (39.0, 39.0, 39.0, 39.0, 9.0, 9.0, 9.0)

# Inertials: (mass [kg], CoM xyz [m], (ixx, ixy, ixz, iyy, iyz, izz) [kg m^2]).
BASE_V12 = (1.697, (-0.000648, -0.000166, 0.084487), (0.004622, 9e-06, 6e-05, 0.004495, 9e-06, 0.002079))

LINKS_V12 = (
    (1.3773, (-2.3e-05, -0.010364, -0.07336), (0.00457, 1e-06, 2e-06, 0.004831, 0.000448, 0.001409)),
    (1.1636, (-4.4e-05, -0.09958, -0.013278), (0.011088, 5e-06, 0.0, 0.001072, -0.000691, 0.011255)),
    (1.1636, (-4.4e-05, -0.006641, -0.117892), (0.010932, 0.0, -7e-06, 0.011127, 0.000606, 0.001043)),
    (0.9302, (-1.8e-05, -0.075478, -0.015006), (0.008147, -1e-06, 0.0, 0.000631, -0.0005, 0.008316)),
    (0.6781, (1e-06, -0.009432, -0.063883), (0.001596, 0.0, 0.0, 0.001607, 0.000256, 0.000399)),
    (0.6781, (1e-06, -0.045483, -0.00965), (0.001641, 0.0, 0.0, 0.00041, -0.000278, 0.001641)),
    (0.5006, (-0.000281, -0.011402, -0.029798), (0.000587, 3e-06, 3e-06, 0.000369, 0.000118, 0.000609)),
)

LINKS_NOVISION = (
    (1.377, LINKS_V12[0][1], LINKS_V12[0][2]),
    (1.163, LINKS_V12[1][1], LINKS_V12[1][2]),
    (1.163, LINKS_V12[2][1], LINKS_V12[2][2]),
    (0.93, LINKS_V12[3][1], LINKS_V12[3][2]),
    (0.678, LINKS_V12[4][1], LINKS_V12[4][2]),
    (0.678, LINKS_V12[5][1], LINKS_V12[5][2]),
    (0.364, (-9.3e-05, 0.000132, -0.022905), (0.000214, 0.0, 1e-06, 0.000223, -2e-06, 0.00024)),
)

LINKS_MENAGERIE = LINKS_V12[:6] + (
    (0.5, (0.000281, 0.011402, -0.029798), (0.000587, 3e-06, 3e-06, 0.000369, -0.000118, 0.000609)),
)

VARIANTS = {
    "v12": LINKS_V12,
    "novision": LINKS_NOVISION,
    "menagerie": LINKS_MENAGERIE,
}

# Classic Denavit-Hartenberg table of the Gen3 7-DOF user guide (Kinova Gen3 User Guide,
# "Classic DH parameters"), rows (alpha [rad], a [m], d [m], theta offset [rad]); frame 0 is
# the base frame rotated by alpha = pi, and theta_i = q_i + offset_i.
DH_BASE = (PI, 0.0, 0.0, 0.0)
DH_TABLE = (
    (HALF_PI, 0.0, -(0.1564 + 0.1284), 0.0),
    (HALF_PI, 0.0, -(0.0054 + 0.0064), PI),
    (HALF_PI, 0.0, -(0.2104 + 0.2104), PI),
    (HALF_PI, 0.0, -(0.0064 + 0.0064), PI),
    (HALF_PI, 0.0, -(0.2084 + 0.1059), PI),
    (HALF_PI, 0.0, 0.0, PI),
    (PI, 0.0, -(0.1059 + 0.0615), PI),
)

# Named poses [rad] (Kortex "Home" and "Retract", as in Menagerie's keyframes) and the candle.
POSES = {
    "home": (0.0, 0.26179939, 3.14159265, -2.26892803, 0.0, 0.95993109, 1.57079633),
    "retract": (0.0, -0.34906585, 3.14159265, -2.54818071, 0.0, -0.87266463, 1.57079633),
    "candle": (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
}

GRAVITY_TABLE = (0.0, 0.0, -9.81)
G_STANDARD = 9.80665
