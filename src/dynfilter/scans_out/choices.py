"""The values ``[output.scans]`` and ``dynfilter filter`` accept (no imports: the command line loads it at start-up)."""

#: ``auto``: ``rosbag`` when the input is a ROS bag, ``kitti`` otherwise.
FORMATS = ("auto", "rosbag", "kitti", "ply", "pcd")
MODES = ("drop", "flag")
#: ``auto``: the input bag's own storage (ROS 1 ``.bag``, ROS 2 sqlite3 or mcap); ``sqlite3`` for non-bag inputs.
STORAGES = ("auto", "ros1", "sqlite3", "mcap")
