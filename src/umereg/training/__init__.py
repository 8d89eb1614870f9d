"""Training of the learned coloring (sits on top of the pipeline stages; never imported by them)."""
