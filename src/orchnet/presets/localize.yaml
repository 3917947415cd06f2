# localize section per preset; keys are those of orchnet/settings/localize.py (see docs/localize.md).
# Unlisted keys keep the ROS amcl defaults (odom_alpha1..4 = 0.2, update_min_d = 0.2 m,
# update_min_a = pi/6, resample_interval = 2, laser_z_hit = 0.95, laser_z_rand = 0.05,
# laser_sigma_hit = 0.2 m, laser_likelihood_max_dist = 2.0 m, kld_err = 0.01, kld_z = 0.99).
# tiny: the 12 m x 7 m test orchard (2 rows): fewer particles, a short kidnapping jump (one lane over).
tiny:
  max_particles: 2000
  min_particles: 100
  kidnap_m: 6.0
  loop_top_n: 5
quick:
  max_particles: 5000
  min_particles: 500
  kidnap_m: 15.0
paper:
  max_particles: 5000
  min_particles: 500
  kidnap_m: 15.0
  loop_top_n: 10
