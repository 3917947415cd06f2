# Loop ground truth per preset (paper, section IV-B: r_th = 10 m, window = 600 frames at 10 Hz).
# The window must cover more than r_th of driving, or a pass would loop onto itself: the sim
# presets drive 0.45 m (tiny), 0.1 m (quick, paper) between scans (see docs/sim.md).
tiny:
  r_th: 10.0
  window: 30
quick:
  r_th: 10.0
  window: 150
paper:
  r_th: 10.0
  window: 600
