"""Named access to the 76 JIGSAWS kinematic columns (official layout, 0-based here).

Each arm block has 19 columns: position xyz (m), rotation matrix (row-major, 9), linear velocity xyz
(m/s), rotational velocity xyz (rad/s), gripper angle (rad). Blocks: MTM left, MTM right, PSM left,
PSM right. A name is ``<arm>.<quantity>``, e.g. ``psm_right.pos`` or ``mtm_left.grip``.
"""

from __future__ import annotations

N_COLUMNS = 76
ARMS = ("mtm_left", "mtm_right", "psm_left", "psm_right")
ARM_OFFSET = {"mtm_left": 0, "mtm_right": 19, "psm_left": 38, "psm_right": 57}
# quantity -> (offset inside the arm block, width)
QUANTITIES = {
    "pos": (0, 3),
    "rot": (3, 9),
    "linvel": (12, 3),
    "rotvel": (15, 3),
    "grip": (18, 1),
}

# the components of each quantity, in column order (a column's name: <arm>.<quantity>[.<component>])
COMPONENTS = {
    "pos": ("x", "y", "z"),
    "rot": tuple(f"r{i}{j}" for i in (1, 2, 3) for j in (1, 2, 3)),
    "linvel": ("x", "y", "z"),
    "rotvel": ("x", "y", "z"),
    "grip": ("",),
}
UNITS = {"pos": "m", "rot": "1", "linvel": "m/s", "rotvel": "rad/s", "grip": "rad"}


def column_names() -> tuple[str, ...]:
    """The 76 columns' names in order, e.g. ``mtm_left.pos.x``, ``psm_right.rot.r12``, ``psm_right.grip``."""
    per_arm = [f"{q}.{c}" if c else q for q in QUANTITIES for c in COMPONENTS[q]]
    return tuple(f"{arm}.{name}" for arm in ARMS for name in per_arm)


def column_slice(name: str) -> slice:
    """The 0-based column slice of ``<arm>.<quantity>``; ValueError names what is unknown."""
    try:
        arm, quantity = name.split(".")
    except ValueError:
        raise ValueError(f"column name {name!r} is not of the form <arm>.<quantity>") from None
    if arm not in ARM_OFFSET:
        raise ValueError(f"unknown arm {arm!r} in {name!r}; known: {', '.join(ARMS)}")
    if quantity not in QUANTITIES:
        raise ValueError(f"unknown quantity {quantity!r} in {name!r}; known: {', '.join(QUANTITIES)}")
    off, width = QUANTITIES[quantity]
    start = ARM_OFFSET[arm] + off
    return slice(start, start + width)


def psm_arm(side: str) -> str:
    """``right`` -> ``psm_right`` (the instrument whose position is estimated)."""
    if side not in ("left", "right"):
        raise ValueError(f"arm must be 'left' or 'right', not {side!r}")
    return f"psm_{side}"
