import sys

try:
    from services.ros2_bridge.service import main
except ModuleNotFoundError as exc:  # the ros2 extra (rosbags, mcap) is not installed
    if exc.name not in ("rosbags", "mcap"):
        raise
    sys.exit(f"services.ros2_bridge needs {exc.name}: pip install -e '.[ros2]' (make install-ros2)")

main()
