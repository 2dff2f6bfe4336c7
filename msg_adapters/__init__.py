"""ROS message <-> numpy adapters, duck-typed so rclpy messages and mcap-decoded messages work alike.

Readers use attribute access only; writers build rclpy messages (ROS packages are imported inside the functions)
and the ``*_dict`` variants build plain dicts for mcap_ros2's writer. Schemas for MCAP channels: ``schemas``.
"""

from msg_adapters.camera import (
    DISTORTION_MODELS,
    CameraModel,
    RectificationMaps,
    camera_info_to_intrinsics,
    distort_points,
    intrinsics_to_camera_info,
    intrinsics_to_camera_info_dict,
    rectification_maps,
    undistort_depth,
    undistort_image,
    undistort_points,
)
from msg_adapters.errors import (
    CameraModelError,
    InvalidCalibrationError,
    UnknownMessageTypeError,
    UnsupportedDistortionModelError,
    UnsupportedEncodingError,
)
from msg_adapters.images import (
    compressed_to_numpy,
    image_to_numpy,
    image_to_rgb,
    numpy_to_compressed,
    numpy_to_compressed_dict,
    numpy_to_image,
    numpy_to_image_dict,
)
from msg_adapters.pointcloud import (
    pointcloud2_from_arrays,
    pointcloud2_from_arrays_dict,
    pointcloud2_to_arrays,
    pointcloud2_to_structured,
)
from msg_adapters.poses import (
    StampedTransform,
    header_dict,
    matrix_to_pose,
    matrix_to_pose_dict,
    matrix_to_transform_stamped,
    matrix_to_transform_stamped_dict,
    ns_to_stamp_dict,
    odometry_to_matrix,
    pose_stamped_to_matrix,
    pose_to_matrix,
    stamp_to_ns,
    tf_message_to_transforms,
    transform_to_matrix,
)
from msg_adapters.schemas import ros2msg_schema

__all__ = [
    "DISTORTION_MODELS",
    "CameraModel",
    "CameraModelError",
    "InvalidCalibrationError",
    "RectificationMaps",
    "StampedTransform",
    "UnknownMessageTypeError",
    "UnsupportedDistortionModelError",
    "UnsupportedEncodingError",
    "camera_info_to_intrinsics",
    "compressed_to_numpy",
    "distort_points",
    "header_dict",
    "image_to_numpy",
    "image_to_rgb",
    "intrinsics_to_camera_info",
    "intrinsics_to_camera_info_dict",
    "matrix_to_pose",
    "matrix_to_pose_dict",
    "matrix_to_transform_stamped",
    "matrix_to_transform_stamped_dict",
    "ns_to_stamp_dict",
    "numpy_to_compressed",
    "numpy_to_compressed_dict",
    "numpy_to_image",
    "numpy_to_image_dict",
    "odometry_to_matrix",
    "pointcloud2_from_arrays",
    "pointcloud2_from_arrays_dict",
    "pointcloud2_to_arrays",
    "pointcloud2_to_structured",
    "pose_stamped_to_matrix",
    "pose_to_matrix",
    "rectification_maps",
    "ros2msg_schema",
    "stamp_to_ns",
    "tf_message_to_transforms",
    "transform_to_matrix",
    "undistort_depth",
    "undistort_image",
    "undistort_points",
]
