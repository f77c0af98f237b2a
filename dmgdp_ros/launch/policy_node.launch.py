"""Full ROS installs: ros2 launch dmgdp_ros policy_node.launch.py model_path:=/path/policy.onnx
    [namespace:=robot1] [use_sim_time:=true] [params_file:=my.yaml] [autostart:=false]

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
from launch_ros.parameter_descriptions import ParameterValue


def generate_launch_description():
    default_params = os.path.join(get_package_share_directory("dmgdp_ros"), "config", "policy_node.yaml")
    return LaunchDescription([
        DeclareLaunchArgument("model_path", description="exported DMGDP policy (.onnx)"),
        DeclareLaunchArgument("model_sha256", default_value="", description="refuse any other model file"),
        DeclareLaunchArgument("namespace", default_value="", description="the node's namespace, e.g. robot1"),
        DeclareLaunchArgument("use_sim_time", default_value="false",
                              description="true under a simulator publishing /clock (the watchdog stays on steady time)"),
        DeclareLaunchArgument("params_file", default_value=default_params,
                              description="parameters file (its `/**:` key applies under any namespace)"),
        DeclareLaunchArgument("autostart", default_value="true",
                              description="false: wait for a lifecycle manager to configure and activate"),
        DeclareLaunchArgument("discovery_range", default_value="LOCALHOST",
                              description="ROS_AUTOMATIC_DISCOVERY_RANGE: LOCALHOST, SUBNET or SYSTEM_DEFAULT"),
        SetEnvironmentVariable("ROS_AUTOMATIC_DISCOVERY_RANGE", LaunchConfiguration("discovery_range")),
        Node(package="dmgdp_ros", executable="policy_node", name="policy_node", output="screen",
             namespace=LaunchConfiguration("namespace"),
             parameters=[LaunchConfiguration("params_file"),
                         {"model_path": LaunchConfiguration("model_path"),
                          "model_sha256": LaunchConfiguration("model_sha256"),
                          "use_sim_time": ParameterValue(LaunchConfiguration("use_sim_time"), value_type=bool),
                          "autostart": ParameterValue(LaunchConfiguration("autostart"), value_type=bool)}]),
    ])
