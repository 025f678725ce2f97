"""The closed loop: the servo pipeline, trials and runs, recorded sequences, scale-out of trials."""
