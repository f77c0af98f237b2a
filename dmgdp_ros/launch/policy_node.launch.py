"""Full ROS installs: ros2 launch dmgdp_ros policy_node.launch.py model_path:=/path/policy.onnx"""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node


def generate_launch_description():
    params = os.path.join(get_package_share_directory("dmgdp_ros"), "config", "policy_node.yaml")
    return LaunchDescription([
        DeclareLaunchArgument("model_path", description="exported DMGDP policy (.onnx)"),
        Node(package="dmgdp_ros", executable="policy_node", name="policy_node", output="screen",
             parameters=[params, {"model_path": LaunchConfiguration("model_path")}]),
    ])
