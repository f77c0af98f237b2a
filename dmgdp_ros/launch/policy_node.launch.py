"""Full ROS installs: ros2 launch dmgdp_ros policy_node.launch.py model_path:=/path/policy.onnx

DDS discovery stays on this host unless you widen it (discovery_range:=SUBNET, or SYSTEM_DEFAULT for
ROS's own default): a policy node drives actuators, so by default nothing beyond this machine finds
it, publishes observations to it or sets its parameters. Widen it when the robot's drivers run on
another computer; then restrict who may set parameters with SROS2 (README, "On a robot").
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, SetEnvironmentVariable
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node


def generate_launch_description():
    params = os.path.join(get_package_share_directory("dmgdp_ros"), "config", "policy_node.yaml")
    return LaunchDescription([
        DeclareLaunchArgument("model_path", description="exported DMGDP policy (.onnx)"),
        DeclareLaunchArgument("model_sha256", default_value="", description="refuse any other model file"),
        DeclareLaunchArgument("discovery_range", default_value="LOCALHOST",
                              description="ROS_AUTOMATIC_DISCOVERY_RANGE: LOCALHOST, SUBNET or SYSTEM_DEFAULT"),
        SetEnvironmentVariable("ROS_AUTOMATIC_DISCOVERY_RANGE", LaunchConfiguration("discovery_range")),
        Node(package="dmgdp_ros", executable="policy_node", name="policy_node", output="screen",
             parameters=[params, {"model_path": LaunchConfiguration("model_path"),
                                  "model_sha256": LaunchConfiguration("model_sha256")}]),
    ])
