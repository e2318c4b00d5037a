"""The relative-state estimator: a filterpy Kalman filter with thrust as input, and a fixed-interval smoother."""
