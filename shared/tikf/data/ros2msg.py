"""The ROS 2 message definitions tikf reads and writes, as ROS 2 bags embed them.

Each ``.msg`` text is that of ROS 2 Jazzy's ``common_interfaces`` / ``rcl_interfaces`` (comments included). A bag's
schema for a type is its ``ros2msg`` *complete definition* (rosbag2's ``LocalMessageDefinitionSource``): the type's
own text, then each dependency not yet given — in sorted order, depth first — after a line of 80 ``=`` and a line
``MSG: <type as the field names it>`` (e.g. ``MSG: std_msgs/Header``). Schema encoding ``ros2msg``, message encoding
``cdr``.
"""

from __future__ import annotations

import re

SCHEMA_ENCODING = "ros2msg"
MESSAGE_ENCODING = "cdr"
DELIMITER = "=" * 80 + "\n"

POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
POSE_COV_STAMPED = "geometry_msgs/msg/PoseWithCovarianceStamped"
TWIST_STAMPED = "geometry_msgs/msg/TwistStamped"
JOINT_STATE = "sensor_msgs/msg/JointState"

MSG = {
    # (the nanosec comment ends in a space in the original file)
    "builtin_interfaces/msg/Time": """\
# This message communicates ROS Time defined here:
# https://design.ros2.org/articles/clock_and_time.html

# The seconds component, valid over all int32 values.
int32 sec

# The nanoseconds component, valid in the range [0, 1e9), to be added to the seconds component.\x20
# e.g.
# The time -1.7 seconds is represented as {sec: -2, nanosec: 3e8}
# The time 1.7 seconds is represented as {sec: 1, nanosec: 7e8}
uint32 nanosec
""",
    "std_msgs/msg/Header": """\
# Standard metadata for higher-level stamped data types.
# This is generally used to communicate timestamped data
# in a particular coordinate frame.

# Two-integer timestamp that is expressed as seconds and nanoseconds.
builtin_interfaces/Time stamp

# Transform frame with which this data is associated.
string frame_id
""",
    "geometry_msgs/msg/Point": """\
# This contains the position of a point in free space
float64 x
float64 y
float64 z
""",
    "geometry_msgs/msg/Quaternion": """\
# This represents an orientation in free space in quaternion form.

float64 x 0
float64 y 0
float64 z 0
float64 w 1
""",
    "geometry_msgs/msg/Pose": """\
# A representation of pose in free space, composed of position and orientation.

Point position
Quaternion orientation
""",
    "geometry_msgs/msg/PoseStamped": """\
# A Pose with reference coordinate frame and timestamp

std_msgs/Header header
Pose pose
""",
    "geometry_msgs/msg/PoseWithCovariance": """\
# This represents a pose in free space with uncertainty.

Pose pose

# Row-major representation of the 6x6 covariance matrix
# The orientation parameters use a fixed-axis representation.
# In order, the parameters are:
# (x, y, z, rotation about X axis, rotation about Y axis, rotation about Z axis)
float64[36] covariance
""",
    "geometry_msgs/msg/PoseWithCovarianceStamped": """\
# This expresses an estimated pose with a reference coordinate frame and timestamp

std_msgs/Header header
PoseWithCovariance pose
""",
    "geometry_msgs/msg/Vector3": """\
# This represents a vector in free space.

# This is semantically different than a point.
# A vector is always anchored at the origin.
# When a transform is applied to a vector, only the rotational component is applied.

float64 x
float64 y
float64 z
""",
    "geometry_msgs/msg/Twist": """\
# This expresses velocity in free space broken into its linear and angular parts.

Vector3  linear
Vector3  angular
""",
    "geometry_msgs/msg/TwistStamped": """\
# A twist with reference coordinate frame and timestamp

std_msgs/Header header
Twist twist
""",
    "sensor_msgs/msg/JointState": """\
# This is a message that holds data to describe the state of a set of torque controlled joints.
#
# The state of each joint (revolute or prismatic) is defined by:
#  * the position of the joint (rad or m),
#  * the velocity of the joint (rad/s or m/s) and
#  * the effort that is applied in the joint (Nm or N).
#
# Each joint is uniquely identified by its name
# The header specifies the time at which the joint states were recorded. All the joint states
# in one message have to be recorded at the same time.
#
# This message consists of a multiple arrays, one for each part of the joint state.
# The goal is to make each of the fields optional. When e.g. your joints have no
# effort associated with them, you can leave the effort array empty.
#
# All arrays in this message should have the same size, or be empty.
# This is the only way to uniquely associate the joint name with the correct
# states.

std_msgs/Header header

string[] name
float64[] position
float64[] velocity
float64[] effort
""",
}

# a field's type at the start of a line, as rosbag2 finds dependencies ("foo_msgs/Bar" in "foo_msgs/Bar[] bar")
_FIELD_TYPE = re.compile(r"(?:^|\n)\s*([a-zA-Z0-9_/]+)(?:\[[^\]]*\])?\s+")
_PRIMITIVES = {"bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16", "int32", "uint32",
               "int64", "uint64", "string"}


def _full_name(name: str) -> str:
    """``std_msgs/Header`` or ``std_msgs/msg/Header`` → ``std_msgs/msg/Header``."""
    parts = name.split("/")
    return f"{parts[0]}/msg/{parts[1]}" if len(parts) == 2 else name


def _dependencies(text: str, package: str) -> list[str]:
    deps = set()
    for m in _FIELD_TYPE.finditer(text):
        t = m.group(1)
        if t in _PRIMITIVES:
            continue
        deps.add(t if "/" in t else f"{package}/{t}")
    return sorted(deps)


def definition(datatype: str) -> str:
    """The complete ``ros2msg`` definition of ``datatype`` (e.g. ``geometry_msgs/msg/PoseStamped``), as rosbag2
    writes it into a bag's schema."""
    seen: set[str] = set()

    def text_of(name: str) -> str:
        full = _full_name(name)
        own = MSG[full]
        out = own
        for dep in _dependencies(own, full.split("/")[0]):
            if _full_name(dep) not in seen:
                seen.add(_full_name(dep))
                out += "\n" + DELIMITER + f"MSG: {dep}\n" + text_of(dep)
        return out

    return text_of(datatype)


def stamp(ns: int) -> dict:
    """A ``builtin_interfaces/Time`` of ``ns`` nanoseconds (floor division: ``nanosec`` in [0, 1e9))."""
    sec, nanosec = divmod(int(ns), 10**9)
    return {"sec": sec, "nanosec": nanosec}


def header(ns: int, frame_id: str) -> dict:
    return {"stamp": stamp(ns), "frame_id": frame_id}
