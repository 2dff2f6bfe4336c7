"""Launch opennerf_node with config/opennerf.yaml; the main parameters can be overridden as launch arguments.

    ros2 launch ros2_opennerf opennerf.launch.py image_topic:=/camera/color/image_raw pose_topic:=/orb/pose
    ros2 launch ros2_opennerf opennerf.launch.py params_file:=/path/to/my_opennerf.yaml
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch_ros.actions import Node

from launch import LaunchDescription

OVERRIDABLE = ("image_topic", "camera_info_topic", "pose_topic", "depth_topic", "fixed_frame", "backend",
               "models_dir", "device", "load_checkpoint", "checkpoint_path", "camera_frame_extrinsic")
"""String parameters that are launch arguments too; an empty argument keeps the YAML's value."""


def _node(context, *args, **kwargs):
    values = context.launch_configurations
    overrides = {name: values[name] for name in OVERRIDABLE if values.get(name, "")}
    return [
        Node(
            package="ros2_opennerf",
            executable="opennerf_node",
            name="opennerf",
            output="screen",
            emulate_tty=True,
            parameters=[values["params_file"], overrides],
        )
    ]


def generate_launch_description() -> LaunchDescription:
    config = os.path.join(get_package_share_directory("ros2_opennerf"), "config", "opennerf.yaml")
    arguments = [DeclareLaunchArgument("params_file", default_value=config, description="ros__parameters YAML")]
    arguments += [
        DeclareLaunchArgument(name, default_value="", description=f"{name} (empty: the YAML's value)")
        for name in OVERRIDABLE
    ]
    return LaunchDescription([*arguments, OpaqueFunction(function=_node)])
