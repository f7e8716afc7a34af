"""The ROS 2 bridge service: the run's robots as ROS 2 topics over rmw_zenoh (docs/ros2.md).

`service` (the bridge and the process: `python -m services.ros2_bridge`, which the launcher
starts for `crossllm run --ros2`) and `encode` (the CDR payloads and the rosbag2-compatible MCAP).
The key expressions, tokens and conventions are pure and live in shared/ros2.py; the raw Zenoh
session in services/bus/zenoh_ros.py.
"""

from services.ros2_bridge.service import Bridge, main, serve

__all__ = ["Bridge", "main", "serve"]
