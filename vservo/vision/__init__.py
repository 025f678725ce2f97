"""What the camera sees: image moments and targets, visual features and their interaction matrices, the servo
laws, calibration."""
