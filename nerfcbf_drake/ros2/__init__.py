"""ROS 2 without a ROS install: the product's arrays as ROS 2 messages (`messages`), DDS
publishers and subscribers in Drake's shape (`dds`, `systems`), MCAP recordings (`record`)
and replay of a recording through the filter (`replay`).

Messages are `rosbags`' ROS 2 Jazzy types, (de)serialized by `rosbags`; DDS is `cyclonedds`
from PyPI, named as ROS 2's `rmw_cyclonedds_cpp` names topics and types, so a ROS 2 node on
the same domain talks to these systems. Everything here is `pip install nerfcbf-drake[ros2]`.
"""
