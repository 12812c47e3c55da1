"""Message builders and hostile values for the tests."""

from __future__ import annotations

import time

from hypothesis import strategies as st

from cbfswarm import wire


def pose(
    robot: str,
    x: float,
    y: float,
    tick: int | None = None,
    stamp: float | None = None,
    *,
    theta: float = 0.0,
    source: str = "sim",
) -> wire.Pose:
    """A pose of ``robot`` at (x, y) in the world frame: heading 0, from the simulator,
    stamped now, unless told otherwise."""
    return wire.Pose(
        robot=robot,
        stamp_s=time.time() if stamp is None else stamp,
        frame="world",
        x_m=x,
        y_m=y,
        theta_rad=theta,
        source=source,
        tick=tick,
    )


# Arbitrary msgpack-encodable values (what a buggy or hostile client could send).
msgpack_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(min_value=-(2**63), max_value=2**64 - 1)
    | st.floats()
    | st.text(max_size=20)
    | st.binary(max_size=20),
    lambda children: (
        st.lists(children, max_size=5) | st.dictionaries(st.text(max_size=4), children, max_size=5)
    ),
    max_leaves=20,
)
