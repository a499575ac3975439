# Ground: exact instance segmentation of the identified body.
ground: segmentation
keep_fraction: 1.0               # exact masks have no outliers: dropping the farthest 20 % only shrinks the obstacle
