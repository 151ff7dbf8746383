"""Filtered scans out, in the formats other SLAM systems read (``[output.scans]``, ``dynfilter filter``).

One module a job: :mod:`.bag_writer` (ROS bags, copied through or generated) with
:mod:`.bag_parts` (crash-safe parts) and :mod:`.pointcloud2` (the messages),
:mod:`.kitti_folder`, :mod:`.cloud_folder` with :mod:`.cloud_files` (PLY/PCD),
:mod:`.labels` (SemanticKITTI), :mod:`.observer` (drives them), :mod:`.filter_command`.
The modules are imported one by one (``dynfilter.scans_out.observer``): the command line loads only
the ``filter`` command's.
"""
