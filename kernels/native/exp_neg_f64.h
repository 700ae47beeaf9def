// exp(-x) per lane (float64: the gradient checks). Pasted into seg_lanes.h.
for (int l = 0; l < LANE_COUNT; ++l) y[l] = wp::exp(-x[l]);
