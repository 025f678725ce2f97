"""What a run leaves behind: plots, annotated videos, safe file writes."""
