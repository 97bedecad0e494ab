"""In-process closed loops against the simulator model (19): simulation, ground-truth tracking,
figures and the NMPC benchmark."""
