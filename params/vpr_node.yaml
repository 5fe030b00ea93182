# vpr_node parameters (ros2 run dad_ros vpr_node --ros-args --params-file THIS).
# Generated from dad_ros/pipeline/node_config.py (NodeConfig) by `make params`: edit the
# field there, then regenerate. Read-only ones (paths, topics, device) are fixed once
# the node runs.
# Keyed /** so it applies under any namespace and node name (/robot1/vpr_node, ...);
# relative topics resolve under the namespace: remap them onto the camera.
'/**':
  ros__parameters:
    # SALAD checkpoint (official flat layout) the encoder is built from (read-only)
    base_checkpoint: ''
    # DAD checkpoint (dad.pt) with the depth embedding; empty: RGB teacher descriptors only
    # (read-only)
    dad_checkpoint: ''
    # descriptor map directory; reopened and extended on restart; {ros_home} is $ROS_HOME (~/.ros
    # when unset), {namespace} the node's namespace (/robot1; empty at the root) (read-only)
    map_path: '{ros_home}/dad_ros{namespace}/map'
    # delete every keyframe of the map at start-up (read-only)
    reset_map_on_start: false
    # add keyframes to the map after querying it (false: localise against a fixed map)
    insert_keyframes: true
    # fleet map (postgresql:// URI) the embedded map is synced with in the background: uploads the
    # keyframes, downloads the other robots' codes for cross-robot loops offline; empty: no sync
    # (read-only)
    fleet_uri: ''
    # robot name this node uploads as (needed with fleet_uri) (read-only)
    fleet_robot: ''
    # fleet sync interval, and the retry interval while the server is unreachable (s) [0.1, 3600]
    # (read-only)
    fleet_sync_period_s: 2.0
    # RGB image topic (relative: under the node namespace; remap it onto the camera, e.g.
    # rgb/image:=/camera/color/image_raw) (read-only)
    rgb_topic: 'rgb/image'
    # depth image topic, registered to the colour camera (e.g.
    # /camera/aligned_depth_to_color/image_raw); empty: RGB only (teacher descriptors) (read-only)
    depth_topic: 'depth/image'
    # nav_msgs/Odometry topic for keyframe poses and distance keyframing; empty: no odometry
    # (read-only)
    odom_topic: 'odom'
    # RGB transport as image_transport names it: raw (Image on rgb_topic), compressed
    # (CompressedImage on rgb_topic/compressed) or auto (compressed when rgb_topic ends in
    # /compressed) (auto|raw|compressed) (read-only)
    rgb_transport: 'auto'
    # depth transport: raw (Image 16UC1/32FC1 on depth_topic), compressedDepth (on
    # depth_topic/compressedDepth) or auto (compressedDepth when depth_topic ends in
    # /compressedDepth) (auto|raw|compressedDepth) (read-only)
    depth_transport: 'auto'
    # where the DAD student's depth comes from: topic (depth_topic, synchronised with RGB) or dav2
    # (Depth Anything V2 on each RGB keyframe, in the worker thread; no depth subscription)
    # (topic|dav2) (read-only)
    depth_source: 'topic'
    # Depth Anything V2 weights (.pth) for depth_source dav2 (read-only)
    depth_checkpoint: ''
    # relative or metric DAv2 head; auto: the DAD checkpoint's record, else the file name
    # (auto|relative|metric) (read-only)
    depth_kind: 'auto'
    # output range of a metric DAv2 head (m); 0: the DAD checkpoint's record, else the file name
    # (hypersim 20, vkitti 80) [0, 1000] (read-only)
    depth_metric_range_m: 0.0
    # short side of the DAv2 input (px); 0: the DAD checkpoint's record, else 518 [0, 4096]
    # (read-only)
    depth_input_size: 0
    # start even when the depth differs from the DAD checkpoint's record of its training depth (a
    # warning instead of an error) (read-only)
    allow_depth_mismatch: false
    # history depth of the image subscriptions [1, 1000] (read-only)
    qos_depth: 5
    # reliability of the image and CameraInfo subscriptions: best_effort (sensor-data QoS; matches
    # every publisher, a lost fragment loses the image) or reliable (lost fragments are sent again;
    # matches reliable publishers only) (best_effort|reliable) (read-only)
    qos_reliability: 'best_effort'
    # largest RGB-depth header stamp difference paired by the synchroniser (s) [0, 1] (read-only)
    sync_slop_s: 0.05
    # messages kept per input while waiting for a partner [1, 1000] (read-only)
    sync_queue_size: 10
    # largest stamp difference between a frame and the odometry message giving its pose (s) [0, 10]
    odom_max_age_s: 0.25
    # frames waiting for the encoder; when full the oldest is dropped (1: latest wins) [1, 1000]
    # (read-only)
    buffer_size: 1
    # sensor_msgs/CameraInfo topic with the RGB camera's intrinsics (for verification); empty: next
    # to rgb_topic (rgb/image -> rgb/camera_info, relative stays relative) (read-only)
    camera_info_topic: ''
    # fx, fy, cx, cy (px, OpenCV convention) of the RGB images as published, overriding CameraInfo;
    # all 0: use CameraInfo
    camera_intrinsics: [0.0, 0.0, 0.0, 0.0]
    # torch device: cpu, cuda, cuda:N or auto (cuda when available) (cpu|cuda|cuda:N|auto)
    # (read-only)
    device: 'auto'
    # side of the square encoder input (px, multiple of the patch size); the DAD checkpoint's
    # recorded size wins [14, 2044] (read-only)
    image_size: 322
    # encoder number format: fp32, bf16, fp16 (only where the device has fast fp16) or auto (bf16
    # on CPUs with AVX-512 BF16 or AMX and on GPUs with bf16, else fp32), Depth Anything V2's too
    # with depth_source dav2; a map serves every precision (fp32|bf16|fp16|auto) (read-only)
    precision: 'auto'
    # encoder runtime: torch, openvino (CPU only, the dad_ros[openvino] extra), onnxruntime (the
    # dad_ros[onnx] extra) or auto (by CPU kind and load, docs/model.md: torch bf16 with bf16
    # units, OpenVINO fp32 on AVX2 where installed, else torch) (torch|openvino|onnxruntime|auto)
    # (read-only)
    backend: 'auto'
    # onnxruntime execution providers in order, comma-separated (e.g.
    # TensorrtExecutionProvider,CUDAExecutionProvider); empty: the best installed (read-only)
    ort_providers: ''
    # CPU threads of the encoder; 0: OMP_NUM_THREADS when set, else every core the node may use.
    # torch waits passively (OMP_WAIT_POLICY=PASSIVE unless the environment names a policy), so a
    # busy core slows it down instead of stalling it [0, 256] (read-only)
    num_threads: 0
    # depth the encoder input is clipped to and normalised by (m); the DAD checkpoint's recorded
    # value wins [0.1, 1000] (read-only)
    depth_clip_m: 60.0
    # factor applied to decoded depth in metres (fixes cameras with odd units) [1e-06, 1e+06]
    # (read-only)
    depth_scale: 1.0
    # use the RGB teacher descriptor for frames without valid depth instead of dropping them
    teacher_without_depth: false
    # smallest cosine similarity of an accepted candidate [-1, 1]
    min_score: 0.6
    # candidates kept per keyframe [1, 100]
    top_k: 5
    # keyframes of the running session newer than this before the query are never candidates (s)
    # [0, 1e+07]
    exclude_recent_s: 30.0
    # keyframes the robot passed within this travelled distance are never candidates (m, needs
    # odometry); 0: off [0, 1e+06]
    exclude_recent_m: 0.0
    # session: the recency rules apply within the running session only (older sessions always
    # match); all: the time window applies to every session (session|all)
    exclude_scope: 'session'
    # a match within this time of a better match of the same session is a near-duplicate and
    # dropped (s); 0: off [0, 1e+06]
    duplicate_window_s: 2.0
    # a match whose pose lies within this distance of a better match's is a near-duplicate (m); 0:
    # off [0, 1e+06]
    duplicate_radius_m: 0.0
    # consecutive keyframes whose retrieval matches must agree before a match is published (1: off)
    # [1, 100]
    match_consistency_frames: 1
    # map-time tolerance for consecutive matches to agree (s) [0, 1e+06]
    consistency_tolerance_s: 5.0
    # smallest interval between ~/loop_closure messages (LIO-SAM consumes about 1 Hz) (s) [0, 3600]
    loop_closure_min_period_s: 1.0
    # geometric verification of candidates against the features stored with each keyframe (SIFT,
    # PnP RANSAC): auto = on when the DAD student reads depth_topic; on = also subscribe
    # depth_topic for verification alone (teacher or DAv2 descriptors); off = loops go out
    # unverified (auto|on|off) (read-only)
    verify: 'auto'
    # verified loops per keyframe: candidates are verified best score first until this many are
    # accepted [1, 100]
    verify_max_loops: 1
    # candidates that cannot be verified (a map keyframe without stored features, as in maps
    # written before verification, or a query without depth or intrinsics): reject, or pass them to
    # ~/loop_closure unverified (never as edges) (reject|pass)
    verify_unverifiable: 'reject'
    # PnP inliers a verified loop needs [4, 100000]
    verify_min_inliers: 15
    # PnP RANSAC inlier threshold (px) [0.1, 100]
    verify_reproj_px: 3.0
    # Lowe ratio test of the SIFT matches [0.1, 1]
    verify_ratio: 0.85
    # smallest inlier spread (std of the inlier pixels / image size; uniform is 0.29) [0, 0.5]
    verify_min_spread: 0.03
    # SIFT keypoints extracted per keyframe (where depth is valid) [8, 100000]
    verify_max_features: 2000
    # consecutive keyframes whose verified transforms must agree, against map keyframes within
    # consistency_tolerance_s, before their loops are published (1: off) [1, 100]
    verify_consistency_frames: 1
    # largest translation between the loop transform of a keyframe and the one predicted from the
    # previous keyframe's loop and odometry (m) [0, 100]
    verify_consistency_m: 0.5
    # the same for rotation (deg) [0, 180]
    verify_consistency_deg: 5.0
    # smallest stamp interval between keyframes (s) [0, 3600]
    keyframe_min_interval_s: 0.5
    # smallest travelled distance between keyframes when poses are known (m); 0: time only [0,
    # 10000]
    keyframe_min_distance_m: 0.0
    # frame id of markers and candidate poses when odometry gives none (read-only)
    map_frame: 'map'
    # robot base frame: verified loop edges are between base frames; header frame of
    # ~/loop_closure_pose (read-only)
    base_frame: 'base_link'
    # pose of the RGB optical frame in base_frame: x, y, z (m), qx, qy, qz, qw; default: the REP
    # 103 optical-to-body rotation, no offset (read-only)
    camera_to_base: [0.0, 0.0, 0.0, -0.5, 0.5, -0.5, 0.5]
    # interval of /diagnostics messages (s) [0.1, 60] (read-only)
    diagnostics_period_s: 1.0
    # an input without messages this long is silent: a WARN naming it and its type every this many
    # seconds, and /diagnostics WARN (s) [0.1, 3600] (read-only)
    silent_input_s: 5.0
