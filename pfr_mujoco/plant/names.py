"""MuJoCo names of the testbed model, in one place; code reaches model elements by these names."""

CORNERS = ("fl", "fr", "rl", "rr")
"""Corner order used by every per-wheel array: front-left, front-right, rear-left, rear-right."""
FRONT = (True, True, False, False)
LEFT = (True, False, True, False)

CHASSIS_BODY = "chassis"
CHASSIS_JOINT = "chassis"
CHASSIS_GEOM = "body"
OBSTACLE_BODY = "obstacle"
OBSTACLE_GEOM = "obstacle_body"
GROUND_GEOM = "ground"


def wheel_body(c: str) -> str:
    return f"wheel_{c}"


def wheel_geom(c: str) -> str:
    return f"tyre_{c}"


def spin_joint(c: str) -> str:
    return f"spin_{c}"


def susp_joint(c: str) -> str:
    return f"susp_{c}"


def steer_joint(c: str) -> str:
    return f"steer_{c}"


def steer_actuator(c: str) -> str:
    return f"steer_{c}"


def torque_actuator(c: str) -> str:
    return f"torque_{c}"


def load_sensor(c: str) -> str:
    return f"load_{c}"


def linvel_sensor(c: str) -> str:
    return f"linvel_{c}"


def angvel_sensor(c: str) -> str:
    return f"angvel_{c}"
