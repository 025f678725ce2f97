"""The shipped data as the package `vservo.data`: critics, URDF, CiA 402 EDS files, recorded sequences."""
