"""``opennerf_node``: live posed images -> keyframes -> 2D stage and training in workers -> the Query service.

A thin node over the engine: callbacks convert messages to numpy (``msg_adapters``), feed the one stamp-matching code
path (:class:`ros2_opennerf.frames.FrameAssembler`, shared with the bag replay), select keyframes
(:mod:`ros2_opennerf.keyframes`) and enqueue them. Two worker threads do the work: the 2D stage
(``Engine.add_keyframe``) and training (``Engine.train_step``, once ``min_keyframes`` keyframes are in). The Query
service answers from ``Engine.snapshot()`` (a copy made under the engine lock in milliseconds), in a reentrant callback
group of a multi-threaded executor, so several queries are answered at once, a query never waits for the 2D stage and
training pauses only for the copy.

Topics (node name ``opennerf``): subscribes ``image_topic`` (Image, or CompressedImage found from the graph or set by
``image_transport``), ``camera_info_topic``, ``pose_topic`` (PoseStamped or Odometry), ``depth_topic`` and the
ground-truth streams of the simulated backend (``labels_topic``, transient local; ``gt_objects_topic``,
``gt_parts_topic``, ``gt_depth_topic``). Publishes ``~/segmented_cloud`` (PointCloud2 x, y, z, rgb, relevancy;
transient local), ``~/relevancy`` (32FC1), ``~/overlay`` (rgb8) of the last query and ``~/status``
(std_msgs/String JSON) every ``status_period_s``.
Services: ``~/query`` (opennerf_interfaces/srv/Query), ``~/save_checkpoint`` (std_srvs/Trigger).
Parameters: :data:`PARAMETERS` (defaults also in ``config/opennerf.yaml``).

The package, by role: ``parameters`` (declaration and checks), ``edge`` (conversion and validation of every
subscribed message kind, one function each), ``guard`` (what a callback raises: counted under ``rejected`` in
``~/status``, logged throttled, tracebacks of programming errors once per site), ``ingest`` (subscriptions,
discovery, callbacks), ``workers`` (2D stage, training), ``services`` (query, save_checkpoint), ``status`` and
``opennerf_node`` (the class and ``main``).
"""

from ros2_opennerf.node.edge import DEPTH_ENCODINGS, ID_ENCODINGS, InputRejected
from ros2_opennerf.node.ingest import _latched, _sensor
from ros2_opennerf.node.opennerf_node import NODE_NAME, OpenNerfNode, main
from ros2_opennerf.node.parameters import (
    PARAMETERS,
    SPECS,
    NodeConfigError,
    ParamSpec,
    parameter_defaults,
    parse_extrinsic,
    pyramid,
    validate_parameter,
)
from ros2_opennerf.node.services import QueryRejected, fill_response, parse_request, view_from_request

__all__ = [
    "DEPTH_ENCODINGS",
    "ID_ENCODINGS",
    "NODE_NAME",
    "PARAMETERS",
    "SPECS",
    "InputRejected",
    "NodeConfigError",
    "OpenNerfNode",
    "ParamSpec",
    "QueryRejected",
    "_latched",
    "_sensor",
    "fill_response",
    "main",
    "parameter_defaults",
    "parse_extrinsic",
    "parse_request",
    "pyramid",
    "validate_parameter",
    "view_from_request",
]
