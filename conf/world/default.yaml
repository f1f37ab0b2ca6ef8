# Landmark layout (Section 3.4): five landmarks, each the centre of a feedback region
# of radius 0.8 m (Table 3-1 experiment). Shared by `nonholonomic` (feedback regions
# F_j, Assumption 3.2) and `landmarks` (the rendered world) through interpolation.
# Centres are >= 2.6 m apart so regions are disjoint (Assumption 3.4).
region_radius: ${paper.ch3.feedback_region_radius}
landmarks:   # x, y in metres (world frame)
  - [0.0, 0.0]
  - [3.0, 0.0]
  - [6.0, 0.0]
  - [4.5, 2.6]
  - [1.5, 2.6]
