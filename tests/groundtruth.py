"""PX4 SIH's own ground truth, read from the ULog PX4 writes from arming to disarming: the height a vehicle
flew above the ground it took off from, for the tests and the benches that judge heights by it."""
from __future__ import annotations

from pathlib import Path

import numpy as np

TOPIC = "vehicle_local_position_groundtruth"


def truth_heights(log: Path) -> tuple[np.ndarray, np.ndarray]:
    """(boot time s, height m above the ground) of every sample. The ground is the log's lowest point (NED z
    largest): a log may begin a moment into the climb (0.24 m up once), so its first sample is not the ground."""
    from pyulog import ULog

    g = ULog(str(log), [TOPIC]).get_dataset(TOPIC).data
    return g["timestamp"] / 1e6, g["z"].max() - g["z"]
