# nav2_amcl parameters for the kidnapped-robot case: the product likelihood field (likelihood_field_prob) and
# random-particle recovery (Augmented_MCL) without nav2's reset of w_slow/w_fast after each injection.
# A nav2 parameter file: the same keys run nav2's amcl node; graphfuse-only keys are marked "extension".
amcl:
  ros__parameters:
    use_sim_time: true
    robot_model_type: "nav2_amcl::DifferentialMotionModel"
    # Odometry noise: the simulated wheels are good (3 mm/sqrt(m)); nav2's 0.2 defaults would spread the
    # cloud ~10x wider than the odometry error and cost accuracy.
    alpha1: 0.05
    alpha2: 0.01
    alpha3: 0.02
    alpha4: 0.01
    alpha5: 0.0
    laser_model_type: "likelihood_field_prob"
    z_hit: 0.5
    z_rand: 0.5
    sigma_hit: 0.2
    laser_likelihood_max_dist: 2.0
    laser_max_range: -1.0
    laser_min_range: -1.0
    max_beams: 60
    do_beamskip: false
    min_particles: 500
    max_particles: 2000
    pf_err: 0.05
    pf_z: 0.99
    resample_interval: 1
    update_min_d: 0.25
    update_min_a: 0.2
    recovery_alpha_slow: 0.01
    recovery_alpha_fast: 0.1
    global_frame_id: "map"
    odom_frame_id: "odom"
    base_frame_id: "base_link"
    scan_topic: "scan"
    map_topic: "map"
    tf_broadcast: true
    transform_tolerance: 1.0
    set_initial_pose: true
    initial_pose: {x: 0.0, y: 0.0, z: 0.0, yaw: 0.0}
    # --- extensions
    odom_topic: "/wheel/odom"
    random_seed: 0
    recovery_reset_averages: false
