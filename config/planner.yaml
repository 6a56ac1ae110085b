# ROS parameters of the mpemda_planner node with their defaults (docs/interface.md).
# Generated from mpemda_ros/node/parameters.py by scripts/generate_planner_yaml.py: edit the
# table there, not this file (test/test_parameters.py checks that they agree).
# Use: ros2 run mpemda_ros planner --ros-args --params-file config/planner.yaml
# The key /** (every node name and namespace) also reaches a renamed or namespaced node.
/**:
  ros__parameters:
    # planner: ES1 ES2 ES3 VS1 VS2 VS3 APF1 APF2 APF3 APF4 COMPLETE AUTO
    variant: ES3
    # virtual small links per link (real, >= 1), Eq. 10-14
    n: 1.5
    # [start, stop, step] of the n grid that AUTO runs
    n_sweep: [1.0, 3.0, 0.1]
    # design angle psi_max of the selection ranges (deg), below psi_limit_deg
    psi_max_deg: 40.0
    # hard limit on every joint deflection psi_i (deg)
    psi_limit_deg: 42.5
    # link length L (m), > 0
    link_length: 2.0
    # number of links N
    num_links: 8
    # required minimum distance to the obstacles (m)
    clearance: 0.6
    # start point [x, y, z] (m); the platform feeds along +X; overrides the scene file
    start: [0.0, 0.0, 0.0]
    # straight run along +X before the planned part (m); overrides the scene file
    straight_length: 7.0
    # goal [x, y, z] (m) used before any goal_pose; setting it replans to it
    goal: [20.0, 0.0, 0.0]
    # scene YAML (docs/scene_format.md); empty: the installed config/paper_scene.yaml
    scene_file: ''
    # planning frame; messages in another frame are rejected (no tf2)
    frame_id: world
    # on_invalid: replan on new obstacles only when they make the path or the arm violate the
    # clearance; always: on every change
    replan_policy: on_invalid
    # use the goal pose x axis as the approach direction (ES2/VS2)
    use_goal_orientation: false
    # d_aim reading: squared (as printed) or euclidean
    aim_distance: squared
    # apply the J-optimal refinement to the planned path
    refine: false
    # seconds a plan may take: AUTO, COMPLETE and the fallback return the best feasible path found
    # within it, or fail within it plus 10 %
    time_budget: 1.0
    # when the configured variant finds no feasible path, go on with AUTO and the COMPLETE stage
    # inside the same time budget
    fallback: true
    # radius added around every obstacle_cloud point (m)
    cloud.inflation: 0.1
    # voxel size for downsampling obstacle_cloud (m); 0: off
    cloud.voxel_size: 0.0
    # seconds without an obstacle_cloud after which the last cloud is reported stale (WARN, it is
    # kept); 0: never
    cloud.timeout: 2.0
    # cables per link
    cables.per_link: 3
    # radius of the cable holes on the discs (m), > 0
    cables.radius: 0.15
    # distance of the guide discs from the joint centre (m), > 0
    cables.disc_offset: 0.1
    # platform feed speed (m/s) that times the motion, > 0
    feed_speed: 0.5
    # rate of joint_setpoints and cable_commands (Hz), > 0
    setpoint_rate: 20.0
    # stream joint_setpoints and cable_commands
    stream_setpoints: true
    # sensor_msgs/JointState topic whose base_feed joint gives where the arm is (closed loop);
    # empty: open loop, the arm is where the stream put it
    execution.feedback_topic: ''
    # seconds without feedback after which the arm is held (closed loop), > 0
    execution.feedback_timeout: 0.5
    # a plan accepted while the arm rests (idle, done) starts moving by itself; false: on ~/resume
    execution.auto_start: true
    # hold: a blocked arm holds; retract: an obstacle that reaches the body makes the arm retract
    # along the path, and a plan may continue behind the tip
    execution.on_blocked: hold
    # seconds added to time_budget in the stopping distance feed_speed * (time_budget + margin):
    # the motion the guard checks ahead and the prefix a replan keeps (>= 0)
    execution.margin: 0.5
