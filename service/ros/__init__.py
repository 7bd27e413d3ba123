"""ROS 2 front ends of the pipeline: a live node (``imagine ros``) and a bag replay
(``imagine bag``).

Both decode messages into the library's inputs (``planning.pipeline.StereoInput`` /
``LidarInput``), call ``planning.pipeline.plan`` and publish or write its result as
``nav_msgs/OccupancyGrid`` (observed map, completed map, obstacle probability) and
``nav_msgs/Path``; nothing here plans by itself.

* ``messages``: numpy <-> message conversion for rclpy's and rosbags' message classes alike;
* ``sync``: the exact / approximate stamp matcher that pairs synchronised topics;
* ``frames``: decoded frames (messages -> pipeline input) and plan results -> grid layers;
* ``node``: the rclpy node (needs the ``[ros]`` extra);
* ``bag``: rosbag2 / SemanticKITTI replay into an MCAP (needs ``rosbags``, not rclpy);
* ``cli``: the ``ros`` and ``bag`` subcommands (imports stay inside the functions).

Frames: the grid's frame is the velodyne frame (x forward, y left, z up, metres); grids are in
ROS order (row 0 at y_min, ``service.schemas``).
"""
