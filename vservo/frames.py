"""Hand–eye and base-frame transforms of twists.

Default hand–eye mounting (`DEFAULT_HAND_EYE`, T_flange_camera): the paper puts the
camera inside the gripper with camera x along gripper y and camera y along gripper x.
Read literally that is a reflection (det = −1); the project uses the proper rotation
of +90° about the gripper z axis: x_c = +y_g, y_c = −x_g, z_c = +z_g (the camera looks
out along the approach axis).  The camera centre sits on the flange axis, 5 cm in
front of the flange.
"""
from __future__ import annotations

import numpy as np

DEFAULT_HAND_EYE = np.array([
    [0.0, -1.0, 0.0, 0.0],
    [1.0, 0.0, 0.0, 0.0],
    [0.0, 0.0, 1.0, 0.05],
    [0.0, 0.0, 0.0, 1.0],
])
