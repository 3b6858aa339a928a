"""Video files in and out: frame sources for the loop, overlays, progress bars."""
