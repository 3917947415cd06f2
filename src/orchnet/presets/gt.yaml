# Loop ground truth per preset (paper, section IV-B: r_th = 10 m, window = 600 frames).
# The window must cover more than r_th of driving, or a pass would loop onto itself. The sim
# presets space scans 0.45 m (tiny), 0.3 m (quick) and 0.2 m / 0.116 m (paper autumn / summer)
# apart, so the windows below are 13.5 m (tiny) and 60 s of driving (quick: 200 x 0.3 s).
tiny:
  r_th: 10.0
  window: 30
quick:
  r_th: 10.0
  window: 200
paper:
  r_th: 10.0
  window: 600
