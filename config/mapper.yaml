# jointfusion_ros mapper node parameters: every parameter of jointfusion_ros/ros/params.py,
# with its default. Use: ros2 run jointfusion_ros mapper --ros-args --params-file config/mapper.yaml
# [ro] = read-only after start.
mapper:
  ros__parameters:
    voxel_size_m: 0.01  # voxel edge length [m] [ro]
    truncation_m: 0.1  # TSDF truncation distance [m] [ro]
    block_size: 8  # voxels per block edge [ro]
    storage_dtype: "float16"  # storage of TSDF values and label scores: float16 | float32 [ro]
    storage: "host"  # host (touched blocks move per frame) | device (all on the compute device) [ro]
    device: "cpu"  # compute device: cpu | cuda | cuda:N [ro]
    max_blocks: 400000  # memory budget [blocks]; farthest blocks are evicted past it [ro]
    max_weight: 1000.0  # cap of the accumulated weight per voxel [ro]
    device_cache_blocks: 16384  # CUDA with host storage: blocks kept on the GPU between frames (least recently used out); 0 = copy each frame's blocks both ways [ro]
    map_origin_m: [0.0, 0.0, 0.0]  # world position [x, y, z] of the map's origin [m]: the map is stored relative to it (UTM-sized poses keep full precision); outputs are in world coordinates [ro]
    fusion: "auto"  # fusion: auto (v1 on CUDA; tsdf on the CPU, where the network cannot keep up with a camera) | tsdf (classic) | v1 | v2 | v3 (learned) [ro]
    checkpoint: ""  # fusion network checkpoint; empty = the shipped weights [ro]
    classic_mode: "projective"  # classic fusion: projective (voxel-projective TSDF, as Open3D and nvblox) | ray_splat (the paper's ray-sample splat) [ro]
    classic_min_support: 5  # projective fusion: neighbours (of 8) within 3 % a depth pixel needs to be fused (drops speckles and flying pixels); 0 = off [ro]
    classic_distance: "ray"  # ray_splat distance: ray (along the ray) | normal (tangent plane) [ro]
    classic_front_m: 0.1  # classic fusion window in front of the surface [m] [ro]
    classic_back_m: 0.04  # classic fusion window behind the surface [m] [ro]
    fusion_resolution: 0  # learned fusion runs on the image downsampled to at most this width [px]; 0 = full image [ro]
    network_precision: "auto"  # learned fusion's network: float32 | bfloat16 (1.7x faster where native) | auto (bfloat16 where the device computes it natively) [ro]
    kernels: "warp"  # map kernels: warp (compiled, CPU and CUDA) | eager (PyTorch reference, slow) [ro]
    kernel_threads: 2  # CPU threads of the map kernels; 0 = one per core [ro]
    min_depth_m: 0.05  # depths below are invalid [m] [ro]
    max_depth_m: 5.0  # depths above are invalid [m] [ro]
    semantics: "net"  # net (own segmenter, needs color_topic) | topic (label and confidence images from topics) | none [ro]
    seg_checkpoint: ""  # segmentation weights for semantics net; empty = the shipped light net [ro]
    seg_flip: true  # semantics net also segments the mirrored image and averages (+0.7 to 1.2 points of 2D mIoU here; about 2x its time) [ro]
    seg_scales: [1.0]  # semantics net: focal lengths to segment at, as multiples of the weights' training focal length (1 to 4 values, each in [0.25, 4]); their class probabilities are averaged [ro]
    label_update: "max"  # voxel label rule: max (most confident label, published) | vote (confidence-weighted running vote) [ro]
    label_score_max: 100.0  # cap of the vote rule's score, so that old labels can be outvoted [ro]
    splat_weight: "frame"  # ray-splat integration (learned fusion, classic_mode ray_splat): frame (unit weights scaled by one factor per frame, (z_med / (f voxel))^2 of its median depth, so min_weight counts frames for any camera) | unit (each sample splats weight 1, the paper) | density (weights scaled by (z / (f voxel))^2 so a frame adds about 1 per observed voxel) | projective (no splat: each voxel takes its pixel's ray observation at its place along the ray, weight 1) [ro]
    classic_blend: 0.25  # learned fusion: after each learned frame the same depth is fused again by projective classic fusion (geometry only), each voxel observation of this weight, so every voxel averages the network's observations (about 1 a frame) with the depth's own; 0 = off (measured better with 2 cm voxels); classic fusion ignores it [ro]
    classic_blend_layer: "separate"  # classic_blend: separate (a classic layer of its own, blended into meshes, points and the occupancy grid when read: the network reads only its own observations; values and weights only, 6 bytes a voxel beside the map's 13) | shared (into the learned map: the network reads the blend) [ro]
    classic_blend_cap: 1.0  # classic_blend_layer separate only: a voxel's classic share (classic_blend times its classic weight) is at most this, so where the network has observed a voxel many times its own observations decide; 0 = no cap [ro]
    label_map: "scannet20"  # label map name (config/labels/NAME.yaml) or path [ro]
    min_weight: 2.0  # outlier filter: voxels with less accumulated weight are not meshed
    color_mode: "label"  # mesh and point colours: label (palette) | rgb (fused colour)
    mesh_chunk_blocks: 2  # blocks per mesh chunk edge (one marker per chunk) [ro]
    label_vote_radius: 0  # label cleaning at meshing: majority of the (2r+1)^3 neighbours; 0 = off
    world_frame: "map"  # frame id of the published map
    mesh_rate_hz: 1.0  # mesh marker publishing rate [Hz], while subscribed; 0 = off [ro]
    mesh_budget_ms: 250.0  # CPU time one mesh refresh may spend copying and meshing chunks [ms]; the chunks left wait for the next (changed longest ago first); 0 = unbounded [ro]
    points_rate_hz: 0.5  # point cloud publishing rate [Hz], while subscribed; 0 = off [ro]
    occupancy_rate_hz: 0.5  # occupancy grid publishing rate [Hz], while subscribed; 0 = off [ro]
    diagnostics_rate_hz: 1.0  # diagnostics publishing rate [Hz]; 0 = off [ro]
    occupancy_resolution_m: 0.05  # occupancy grid cell size [m]
    occupancy_z_min_m: 0.1  # lowest height of the occupancy band [m]
    occupancy_z_max_m: 1.8  # highest height of the occupancy band [m]
    depth_topic: "/camera/depth/image_raw"  # depth image (16UC1 mm or 32FC1 m); a name ending in /compressedDepth or /compressed: CompressedImage [ro]
    color_topic: "/camera/color/image_raw"  # colour image (rgb8, bgr8, rgba8, bgra8; /compressed: JPEG or PNG); empty = none [ro]
    info_topic: "/camera/depth/camera_info"  # camera info of the depth image [ro]
    pose_topic: "/camera/pose"  # pose T_W_C of the optical frame [ro]
    pose_type: "pose"  # pose message: pose (PoseStamped) | odometry (nav_msgs/Odometry) [ro]
    label_topic: "/camera/semantic/image_raw"  # label image (mono8 or 16UC1 ids; /compressed: PNG) [ro]
    confidence_topic: "/camera/semantic/confidence"  # label confidence (32FC1); empty = 1 [ro]
    input_qos: "sensor"  # input QoS: sensor (best effort, matches both) | reliable [ro]
    sync_tolerance_s: 0.02  # largest stamp difference of one frame's messages [s]
    sync_timeout_s: 1.0  # a depth image waits this long for its pose and images [s]
    queue_policy: "latest"  # latest (drop backlog, live robots) | all (every frame, replay)
    queue_size: 8  # synchroniser buffer per input [messages] [ro]
    max_pose_jump_m: 1.0  # frames whose pose jumps farther within 1 s are dropped [m]
    max_stamp_jump_s: 10.0  # messages whose stamp jumps from their stream by more than this (beyond the time that passed) are dropped; 3 in a row start a new timeline [s]; 0 = off
    output_dir: "jointfusion_output"  # where ~/save_map writes mesh.ply, map.npz, ...
    save_on_shutdown: false  # save the map to output_dir on SIGINT / SIGTERM
    load_map_path: ""  # map.npz to continue from at start; empty = new map [ro]
