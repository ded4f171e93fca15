"""What a run leaves behind: atomic writes and readers, VTK image data, plots, progress, the run folder."""
