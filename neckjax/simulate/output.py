"""Tables of trajectories."""

from __future__ import annotations


def trajectory_table(names, ts, q, u):
    """DataFrame of one run: time, the coordinates (rad), then <coordinate>_speed (rad/s)."""
    import numpy as np
    import pandas as pd

    data = {"time": np.asarray(ts)}
    data.update({n: np.asarray(q)[:, k] for k, n in enumerate(names)})
    data.update({f"{n}_speed": np.asarray(u)[:, k] for k, n in enumerate(names)})
    return pd.DataFrame(data)

