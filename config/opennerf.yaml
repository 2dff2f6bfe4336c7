# Parameters of opennerf_node (every one; defaults as declared in ros2_opennerf/node.py PARAMETERS).
# Use: opennerf_node --ros-args --params-file config/opennerf.yaml   (or launch/opennerf.launch.py)
# Parameters marked (dynamic) may be changed while the node runs; the others are read at start.
opennerf:
  ros__parameters:
    # Colour image topic (sensor_msgs/Image or CompressedImage).
    image_topic: "/camera/image_raw"
    # auto (Image, else <image_topic>/compressed, from the graph), raw or compressed.
    image_transport: "auto"
    # sensor_msgs/CameraInfo of the image.
    camera_info_topic: "/camera/camera_info"
    # Pose of the camera optical frame in fixed_frame (PoseStamped or Odometry); empty: TF (/tf, /tf_static) when
    # tf2 messages are importable.
    pose_topic: "/camera/pose"
    # auto (from the graph), PoseStamped or Odometry.
    pose_type: "auto"
    # Optional depth Image (16UC1 mm or 32FC1 m) aligned with the image; empty: none.
    depth_topic: "/camera/depth"
    # Odometry only: the camera optical frame in the odometry's child frame, as 'x y z qx qy qz qw' (metres, unit
    # quaternion); empty: /tf_static when tf2 messages are importable, else the child frame must be the image's
    # frame (or empty).
    camera_frame_extrinsic: ""
    # Frame of the poses and of every output (clouds, boxes).
    fixed_frame: "world"
    # std_msgs/String SceneLabels JSON (simulated backend).
    labels_topic: "/opennerf/gt/labels"
    # 16UC1 object-id images (simulated backend).
    gt_objects_topic: "/opennerf/gt/objects"
    # 16UC1 part-id images (simulated backend).
    gt_parts_topic: "/opennerf/gt/parts"
    # Ground-truth depth images (32FC1 metres or 16UC1 mm) for the simulated backend's viewing-angle and occlusion
    # effects where there is no depth camera; the field never reads them.
    gt_depth_topic: "/opennerf/gt/depth"
    # History depth of the sensor-data QoS subscriptions.
    sensor_queue_depth: 10
    # Reliability of the image, depth, camera_info and annotation subscriptions: best_effort (sensor data),
    # reliable, or auto (reliable where every publisher of the topic offers it, else best effort; decided when the
    # topic first has a publisher). Over DDS, best-effort delivery of 1 MB images drops many of them.
    sensor_reliability: "auto"
    # Largest stamp difference (s) between an image and the samples matched to it. (dynamic)
    slop_s: 0.02
    # Largest gap (s) between two pose samples that is interpolated. (dynamic)
    max_pose_gap_s: 0.5
    # An image is matched with what there is once stamps this much newer arrived (s). (dynamic)
    max_wait_s: 1.0
    # Images (colour, depth, id; raw or compressed) with more pixels than this are refused before they are decoded.
    max_image_pixels: 16777216
    # Images waiting for a match at most (the oldest is decided first).
    max_pending_images: 32
    # Metres moved since the last keyframe that make a keyframe. (dynamic)
    keyframe_min_translation: 0.05
    # Degrees turned since the last keyframe that make a keyframe. (dynamic)
    keyframe_min_rotation_deg: 5.0
    # No keyframe sooner than this after the last one (s). (dynamic)
    keyframe_min_interval_s: 0.0
    # A keyframe after this long without one, even without motion (s; 0 = never by time alone). (dynamic)
    keyframe_max_interval_s: 0.0
    # Keyframes kept at most; at the cap the most redundant one is dropped. (dynamic)
    max_keyframes: 300
    # Memory of the keyframes' arrays kept at most (MiB); at the cap the most redundant keyframe is dropped.
    # (dynamic)
    max_keyframe_memory_mb: 2048.0
    # Keyframes waiting for the 2D stage at most (the oldest is dropped).
    keyframe_queue_size: 16
    # Keyframes needed before training starts (the field is bounded by them). (dynamic)
    min_keyframes: 8
    # Train while keyframes are available. (dynamic)
    training_enabled: true
    # Stop training after this many steps in total (0 = never stop). (dynamic)
    max_train_steps: 0
    # Training steps after which ~/status reports ready (a loaded checkpoint is ready at once). (dynamic)
    ready_steps: 100
    # 2D backend: simulated (driven by the gt streams) or onnx (real models).
    backend: "simulated"
    # Models directory of the onnx backend (see `opennerf models`).
    models_dir: ""
    # Tracker of the onnx backend: geometric (poses + depth) or propagation (video segmentation; needs
    # tracker_readout.onnx).
    onnx_tracker: "geometric"
    # Torch device: auto, cpu or cuda[:N].
    device: "auto"
    # Seed of ray sampling and the simulated backend.
    seed: 0
    # Cap on the map's memory (MiB): its blocks (every layer with its optimiser state) and, up to 15 % of it, the
    # surface cloud that queries read; at the cap the least recently observed regions are dropped from the field
    # (their objects stay in the fused table). 0 = no cap.
    max_map_memory_mb: 3072.0
    # Voxels along the longest side of the first keyframes' bound: fixes the voxel size of the map, which then grows
    # wherever the cameras look (density, colour).
    field_resolution: 128
    # Voxels along the longest side of the finest embedding grid (coarser levels: 1/2 and 1/4 of it).
    embed_resolution: 128
    # Rays per training step.
    rays_per_step: 4096
    # Keyframes wider than this are downscaled for training (the field's rays).
    train_max_width: 320
    # Region proposals, masks, crops and tracking run on keyframes at up to this width (or the camera's, if smaller),
    # independent of train_max_width; their maps are then resampled for training.
    knowledge_max_width: 640
    # sys.setswitchinterval of the node's process (ms; 0 keeps Python's 5 ms): short turns let callbacks and queries
    # in between the training thread's Python work.
    python_switch_interval_ms: 0.5
    # Niceness added to the 2D-stage and training threads (Linux; 0: none): callbacks and queries get the CPU first
    # while those work.
    worker_nice: 10
    # glibc malloc arenas at most (0 keeps glibc's 8 per core): threads that free what others allocated leave less
    # memory stranded in arenas of their own (see heap.py).
    malloc_arena_max: 2
    # glibc serves blocks of at least this many MiB with mmap, which returns them to the system when freed (0:
    # glibc's default, a threshold that rises to 32 MiB as blocks are freed, so the node's tensors of a few MB come
    # from heaps where freed memory stays; see heap.py). 8 kept the resident set of the corridor bench without depth
    # at 4.9 GiB where it rose to 7.6.
    malloc_mmap_threshold_mb: 8.0
    # Every this many seconds the training worker hands the heap's free pages back to the system (glibc
    # malloc_trim; 0: never, the default): resident memory then follows what the node holds, but swings (the soak
    # bench saw dips of 650 MB, grown back within 10 s).
    heap_trim_period_s: 0.0
    # Torch intra-op threads (0 = torch's default).
    torch_threads: 0
    # Default segmentation threshold: median + r * (max - median) of the relevancy (used when a request's threshold
    # <= 0). (dynamic)
    query_relative_threshold: 0.5
    # Relevancy: dot (the paper's) or pairwise (LERF-style against negatives). (dynamic)
    query_mode: "dot"
    # The part-level rule's N: pixels of the part level above the object level's maximum that select the part level
    # (a map point counts the pixels it covers in the latest keyframe). (dynamic)
    part_min_pixels: 100
    # A query reuses the last snapshot while training advanced fewer steps. (dynamic)
    snapshot_max_age_steps: 25
    # Executor threads beyond one per stream, so that several queries are answered at once (the Query service is in
    # a reentrant callback group; queries read a snapshot, not the live field).
    query_threads: 4
    # Publish each query's cloud, relevancy and overlay on ~/ topics. (dynamic)
    publish_results: true
    # Where ~/save_checkpoint (and checkpoint_on_exit) writes, atomically. (dynamic)
    checkpoint_path: "checkpoint.safetensors"
    # Checkpoint loaded at start (the node answers queries at once, and training goes on with new keyframes); empty:
    # none.
    load_checkpoint: ""
    # Save a checkpoint to checkpoint_path when the node stops (SIGINT, SIGTERM) once training has started.
    # (dynamic)
    checkpoint_on_exit: false
    # Period of ~/status (s).
    status_period_s: 1.0
    # The same warning is logged at most once per this many seconds. (dynamic)
    warn_throttle_s: 5.0
