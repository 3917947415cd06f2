# sim section per preset; keys are those of orchnet/settings/sim.py (see docs/sim.md)
# tiny: tests (seconds): 2 short rows, 3 lanes, 1.5 deg azimuth steps, fast robot.
tiny:
  rows: 2
  row_length_m: 12.0
  n_azimuth: 180
  max_range_m: 60.0
  speed_mps: 4.5
  autumn_laps: 2.0
  summer_laps: 1.34
quick: {}
paper: {}
